"""``a2pr bench``: speed figures as JSON (never asserted in tests).

Sub-commands: ``train`` (learner steps/s, FLOPs, matmul utilization, batch and dataset size,
memory, stacked seeds), ``data`` (dataset generation), ``zoo`` (the behavior-policy trainers'
env steps per CPU second: lean SAC, SB3 SAC, SBX SAC), ``denormals`` (a trained checkpoint's
updates with and without flushing denormals), ``eval``, ``load`` and ``soak`` (one learner
through hundreds of short runs with faults: growth and invariants). Each sub-command is one
``_add_*`` function and one handler, so another can be added with a small edit.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from services.cli.options import (
    add_data_dir,
    add_dataset_seed,
    add_dataset_size,
    add_json_out,
    add_rounds,
    train_setting_arguments,
)


def _ints(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected integers separated by commas, got {text!r}") from None


def _names(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("bench", help="benchmarks: learner and dataset speed (JSON)")
    sub = parser.add_subparsers(dest="bench_command", metavar="BENCH_COMMAND")
    _add_train(sub)
    _add_data(sub)
    _add_zoo(sub)
    _add_denormals(sub)
    from services.cli.bench_eval import add_eval_parser

    add_eval_parser(sub)
    from services.cli.bench_load import add_load_parser

    add_load_parser(sub)
    from services.cli.bench_soak import add_soak_parser

    add_soak_parser(sub)
    parser.set_defaults(func=lambda args: (parser.print_help(), 2)[1])


def _emit(result: dict[str, Any], out: Path | None) -> int:
    text = json.dumps(result, indent=2)
    print(text)
    if out is not None:
        out.write_text(text + "\n")
    return 0


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="gradient steps/s, FLOPs, matmul utilization, memory, stacked seeds",
        description="Learner throughput on synthetic Hopper-shaped data (obs 11, act 3).",
    )
    # The learner's process settings, as a2pr train defines them.
    train_setting_arguments(
        p,
        ["device", "threads", "matmul_precision"],
        notes={"matmul_precision": "Of the learner and of the reference matmul."},
    )
    p.add_argument("--seconds", type=float, default=5.0, help="measuring time per figure (default: 5)")
    p.add_argument(
        "--cases",
        type=_names,
        default=None,
        help="comma-separated, from a2pr-official,a2pr-paper-arch,a2pr-paper,td3bc,iql (default: all)",
    )
    p.add_argument("--batch-sizes", type=_ints, default=[256, 1024], help="default: 256,1024")
    p.add_argument("--dataset-sizes", type=_ints, default=[100_000, 2_000_000], help="default: 100000,2000000")
    # A count here (a2pr train --seeds lists the seeds).
    p.add_argument("--seeds", type=int, default=5, help="stacked seeds to compare with one seed (1: skip)")
    p.add_argument("--no-flop-counter", action="store_true", help="skip torch's FlopCounterMode cross-check")
    add_json_out(p)
    p.set_defaults(func=cmd_train)


def cmd_train(args: argparse.Namespace) -> int:
    from a2pr_core.bench.learner import CASES, bench_train

    cases = args.cases or list(CASES)
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        print(f"a2pr bench train: --cases: unknown {unknown}; accepted: {list(CASES)}", file=sys.stderr)
        return 2
    try:
        result = bench_train(
            device=args.device,
            threads=args.threads,
            matmul_precision=args.matmul_precision,
            seconds=args.seconds,
            cases=cases,
            batch_sizes=args.batch_sizes,
            dataset_sizes=args.dataset_sizes,
            seeds=args.seeds,
            flop_counter=not args.no_flop_counter,
            log=lambda m: print(f"... {m}", file=sys.stderr, flush=True),
        )
    except ValueError as exc:
        print(f"a2pr bench train: {exc}", file=sys.stderr)
        return 2
    return _emit(result, args.out)


def _add_data(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "data", help="dataset generation transitions/s", description="Times the dataset factory's in-memory generation."
    )
    p.add_argument(
        "--names",
        type=_names,
        default=["hopper-random", "hopper-medium", "maze"],
        help="datasets (default: hopper-random,hopper-medium,maze; zoo-based ones need a trained zoo)",
    )
    add_dataset_size(p, 20_000)  # not the D4RL sizes: a benchmark's figure in seconds
    add_dataset_seed(p)
    add_json_out(p)
    p.set_defaults(func=cmd_data)


def cmd_data(args: argparse.Namespace) -> int:
    from a2pr_core.bench.learner import bench_data

    return _emit(bench_data(args.names, args.size, args.seed), args.out)


def _add_zoo(sub: argparse._SubParsersAction) -> None:
    from a2pr_core.bench.zoo_trainers import BENCH_TRAINERS

    p = sub.add_parser(
        "zoo",
        help="zoo trainers' env steps per CPU second (lean SAC, SB3 SAC, SBX SAC)",
        description="SAC env steps per CPU second of each zoo trainer, side by side in one "
        "process, same hyperparameters, after the warm-up (docs/datasets.md).",
    )
    p.add_argument("--env", default="hopper", help="default: hopper (Hopper-v5)")
    # --steps: each benchmark's own unit (env steps here, updates for denormals).
    p.add_argument("--steps", type=int, default=2_000, help="timed learning steps per trainer (default: 2000)")
    p.add_argument("--learning-starts", type=int, default=1_000, help="random warm-up steps (default: 1000)")
    p.add_argument("--prime", type=int, default=200, help="untimed learning steps first (JIT; default: 200)")
    add_rounds(p, 1, "the trainers")
    p.add_argument(
        "--trainers",
        type=_names,
        default=list(BENCH_TRAINERS),
        help=f"comma-separated, from {','.join(BENCH_TRAINERS)} (default: all; sbx if installed)",
    )
    add_json_out(p)
    p.set_defaults(func=cmd_zoo)


def cmd_zoo(args: argparse.Namespace) -> int:
    from a2pr_core.bench.zoo_trainers import bench_zoo

    try:
        result = bench_zoo(
            args.env,
            steps=args.steps,
            learning_starts=args.learning_starts,
            prime=args.prime,
            rounds=args.rounds,
            trainers=tuple(args.trainers),
        )
    except ValueError as exc:
        print(f"a2pr bench zoo: {exc}", file=sys.stderr)
        return 2
    return _emit(result, args.out)


def _add_denormals(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "denormals",
        help="a trained checkpoint's update speed with and without flushing denormals, and bit-identity",
        description="From CHECKPOINT (a run's step_*.a2pr), STEPS updates on the run's own dataset with and "
        "without flushing float denormals to zero (TrainConfig.flush_denormal), from the same state and "
        "random draws, alternated --rounds times in one process: steps per CPU second of each, the "
        "ratio, the denormal counts of the starting state, and whether both end with bit-identical "
        "parameters. Run it with one thread (--threads 1 of training; OMP_NUM_THREADS=1).",
    )
    p.add_argument("checkpoint", type=Path, help="a checkpoint file (RUN/checkpoints/step_N.a2pr)")
    p.add_argument("--steps", type=int, default=2000, help="updates per run (default: 2000)")
    add_rounds(p, 2, "the two modes")
    add_data_dir(p)
    add_json_out(p)
    p.set_defaults(func=cmd_denormals)


def cmd_denormals(args: argparse.Namespace) -> int:
    from a2pr_core.bench.learner import bench_denormals
    from a2pr_core.threads import configure_threads

    if args.steps < 1 or args.rounds < 1:
        print(
            f"a2pr bench denormals: --steps and --rounds: expected >= 1, got {args.steps}, {args.rounds}",
            file=sys.stderr,
        )
        return 2
    configure_threads(1)
    try:
        result = bench_denormals(
            args.checkpoint,
            steps=args.steps,
            rounds=args.rounds,
            data_dir=args.data_dir,
            log=lambda m: print(f"... {m}", file=sys.stderr, flush=True),
        )
    except (OSError, ValueError) as exc:
        print(f"a2pr bench denormals: {exc}", file=sys.stderr)
        return 2
    return _emit(result, args.out)
