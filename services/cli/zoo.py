"""``a2pr zoo``: train and list the behavior policies the datasets are collected with."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from services.cli.options import (
    add_data_dir,
    add_dataset_size,
    add_episodes,
    add_json_flag,
    add_no_progress,
    add_png_out,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("zoo", help="behavior-policy zoo (SAC) for the D4RL-style datasets")
    sub = parser.add_subparsers(dest="zoo_command", metavar="ZOO_COMMAND")

    train = sub.add_parser("train", help="train SAC on ENV and ship expert, medium and the medium-replay record")
    train.add_argument("env", help="hopper, halfcheetah, walker2d or ant")
    train.add_argument(
        "--trainer",
        choices=("lean", "sb3"),
        default="lean",
        help="lean (default): a2pr's SAC, deterministic, resumable bit for bit, whole replay "
        "kept; sb3: stable-baselines3's SAC (the first zoo)",
    )
    # --steps, --out, --seed and --eval-episodes: the SAC run's (env steps, its run directory, ...).
    train.add_argument("--steps", type=int, default=None, help="total env steps (default: 1000000 lean, 150000 sb3)")
    train.add_argument("--resume", action="store_true", help="continue the saved run of ENV")
    train.add_argument(
        "--out",
        type=Path,
        default=None,
        help="run directory of the lean trainer (default: $A2PR_ZOO_RUNS_DIR/ENV, ~/.cache/a2pr/zoo-runs/ENV)",
    )
    train.add_argument(
        "--no-ship", action="store_true", help="lean: only train; ship later with `a2pr zoo finalize ENV`"
    )
    train.add_argument("--seed", type=int, default=0, help="SAC seed (default: 0)")
    train.add_argument(
        "--snapshot-every", type=int, default=5_000, help="env steps between saved and evaluated actors (default: 5000)"
    )
    train.add_argument("--eval-episodes", type=int, default=10, help="episodes of each snapshot's evaluation")
    add_no_progress(train)
    train.set_defaults(func=_train)

    finalize = sub.add_parser("finalize", help="re-pick expert/medium from ENV's saved snapshots")
    finalize.add_argument("env", help="hopper, halfcheetah, walker2d or ant")
    finalize.add_argument(
        "--run-dir",
        type=Path,
        default=None,
        help="the run to pick from (default: the lean run of ENV if any, else SB3's)",
    )
    add_episodes(finalize, 100, per="candidate")
    finalize.add_argument(
        "--candidates", type=int, default=3, help="snapshots re-evaluated for expert and for medium (default: 3)"
    )
    finalize.set_defaults(func=_finalize)

    curves = sub.add_parser("curves", help="plot the learning curves of the zoo's runs (PNG)")
    curves.add_argument(
        "envs",
        nargs="*",
        default=["hopper", "walker2d", "halfcheetah"],
        help="default: hopper walker2d halfcheetah (those with a run)",
    )
    curves.add_argument(
        "--runs-dir",
        type=Path,
        default=None,
        help="directory of the runs (default: $A2PR_ZOO_RUNS_DIR, ~/.cache/a2pr/zoo-runs)",
    )
    curves.add_argument(
        "--planned-steps",
        type=int,
        default=1_000_000,
        help="a run short of this is titled 'in progress' (default: 1000000)",
    )
    add_png_out(curves, "zoo_curves.png")
    curves.set_defaults(func=_curves)

    rebuild = sub.add_parser(
        "rebuild",
        help="make every dataset of the shipped zoo and check its sha256",
        description="Makes each MuJoCo dataset of every shipped zoo env (cached files are "
        "reused) and compares the sha256 of its arrays with zoo/ENV/datasets.json; "
        "exit 1 on a mismatch. --record writes the digests instead.",
    )
    rebuild.add_argument("envs", nargs="*", help="default: every env with a shipped zoo")
    rebuild.add_argument("--record", action="store_true", help="write the digests to zoo/ENV/datasets.json")
    add_dataset_size(rebuild)  # smaller for quick checks
    add_data_dir(rebuild)
    add_no_progress(rebuild)
    rebuild.set_defaults(func=_rebuild)

    ls = sub.add_parser("list", help="the zoo's policies and their returns")
    add_json_flag(ls, "the table")
    ls.set_defaults(func=_list)
    parser.set_defaults(func=lambda args: (parser.print_help(), 2)[1])


def _command_line() -> str:
    return "a2pr " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else "a2pr zoo train"


def _train(args: argparse.Namespace) -> int:
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from a2pr_core.data.factory import zoo, zoo_training

    common = dict(
        resume=args.resume,
        seed=args.seed,
        snapshot_every=args.snapshot_every,
        eval_episodes=args.eval_episodes,
        progress=not args.no_progress,
        command=_command_line(),
    )
    try:
        if args.trainer == "lean":
            out = zoo_training.train_lean(
                args.env, steps=args.steps or 1_000_000, run_dir=args.out, ship=not args.no_ship, **common
            )
            if args.no_ship:
                print(f"run in {out}; ship it with `a2pr zoo finalize {args.env} --run-dir {out}`")
                return 0
        else:
            out = zoo_training.train(args.env, steps=args.steps or 150_000, **common)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    _print_env(zoo.load_manifest(args.env))
    print(f"zoo written to {out}")
    return 0


def _finalize(args: argparse.Namespace) -> int:
    from a2pr_core.data.factory import zoo, zoo_training

    try:
        zoo_training.finalize(args.env, episodes=args.episodes, candidates=args.candidates, run_dir=args.run_dir)
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    _print_env(zoo.load_manifest(args.env))
    return 0


def _print_env(m: dict) -> None:
    for level in ("expert", "medium", "random"):
        r = m[level]
        where = f" (step {r['step']})" if "step" in r else ""
        print(
            f"{m['env']:<12} {level:<7}{where}: return {r['return_mean']:.1f} +- {r['return_std']:.1f} "
            f"over {r['episodes']} episodes"
        )


def _list(args: argparse.Namespace) -> int:
    from a2pr_core.data.factory import zoo

    rows = zoo.list_zoo()
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    for row in rows:
        if not row["trained"]:
            print(f"{row['env']:<12} not trained; run `{row['command']}`")
            continue
        e, m = row["expert"], row["medium"]
        print(
            f"{row['env']:<12} {row['steps']:>7} steps  expert {e['return_mean']:8.1f} +- {e['return_std']:6.1f}"
            f"  medium {m['return_mean']:8.1f} +- {m['return_std']:6.1f}  "
            + (f"replay {row['replay_rows']} rows" if row.get("replay_rows") else f"chain {row['chain']} snapshots")
        )
    return 0


def _curves(args: argparse.Namespace) -> int:
    from a2pr_core.data.factory import zoo_training
    from a2pr_core.data.factory.plot import plot_zoo_curves

    runs = {}
    for env in args.envs:
        path = (args.runs_dir / env if args.runs_dir else zoo_training.lean_run_dir(env)) / "evals.json"
        if path.exists():
            runs[env] = json.loads(path.read_text())
    if not runs:
        print(f"error: no run of {args.envs} found (evals.json); train with `a2pr zoo train ENV`", file=sys.stderr)
        return 2
    plot_zoo_curves(runs, args.out, targets=zoo_training.EXPERT_TARGETS, planned_steps=args.planned_steps)
    for env, state in runs.items():
        last = max(state["snapshots"], key=lambda s: s["step"]) if state["snapshots"] else None
        if last:
            print(
                f"{env:<12} {last['step']:>8} steps  last eval {last['return_mean']:8.1f}  "
                f"best eval {max(s['return_mean'] for s in state['snapshots']):8.1f}  "
                f"{state.get('cpu_seconds', 0) / 3600:.2f} cpu-h"
            )
    print(f"curves written to {args.out}")
    return 0


def _rebuild(args: argparse.Namespace) -> int:
    from a2pr_core.data.factory import pins

    try:
        rows = pins.rebuild_datasets(
            args.envs or None, size=args.size, data_dir=args.data_dir, record=args.record, progress=not args.no_progress
        )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    bad = 0
    for r in rows:
        status = (
            "recorded"
            if args.record
            else ("ok" if r["match"] else ("MISMATCH" if r["recorded"] else "no recorded digest"))
        )
        bad += not (args.record or r["match"])
        print(f"{r['name']:<32} {r['sha256'][:16]}  {status}  {r['path']}")
    return 1 if bad else 0
