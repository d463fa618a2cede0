"""``a2pr train`` (local training, no service) and ``a2pr eval CHECKPOINT``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Any

from a2pr_core.config import ConfigError, TrainConfig
from services.cli.options import (
    add_config_arguments,
    add_data_dir,
    add_episodes,
    add_json_flag,
    add_no_progress,
    config_values,
    parse_sigmas,
    train_setting_arguments,
)


def _seed_list(text: str) -> list[int]:
    try:
        seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds expects integers separated by commas, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"--seeds expects distinct non-negative integers, got {text!r}")
    return seeds


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train locally (no service): progress bar, checkpoints, metrics, final score",
        description="Train an offline RL algorithm on a dataset and evaluate it on the task's "
        "environment on the protocol's schedule. Resumes from the newest checkpoint in --out.",
    )
    # Every run setting from TrainConfig (name, type, choices, bounds, default, help).
    add_config_arguments(p, dataclasses.fields(TrainConfig), config_cls=TrainConfig)
    add_data_dir(p)
    p.add_argument(
        "--seeds",
        type=_seed_list,
        default=None,
        metavar="0,1,2",
        help="train these seeds together in one process (stacked parameters); seed N "
        "writes to <out>-sN (default out: runs/<algo>-<task>)",
    )
    # --seeds (a list of run seeds) and --out (the run directory) mean what they do for a run here.
    p.add_argument("--out", type=Path, default=None, help="output directory (default: runs/<algo>-<task>-s<seed>)")
    add_no_progress(p)
    p.set_defaults(func=cmd_train)

    e = sub.add_parser(
        "eval",
        help="evaluate a checkpoint: returns, normalized score, value estimates",
        description="Evaluate a checkpoint file on its task's environment.",
    )
    e.add_argument("checkpoint", type=Path, help="a checkpoint file (OUT/checkpoints/step_XXXXXXXX.a2pr)")
    add_episodes(e, 10, per="evaluation")
    # The evaluation's seed alone (TrainConfig's --seed seeds a whole run): the run's by default.
    e.add_argument("--seed", type=int, default=None, help="evaluation seed (default: the run's seed)")
    # Run settings of TrainConfig the evaluation takes, as a2pr train defines them. Monte-Carlo
    # values cost many rollouts: off here unless asked for (a run's default is TrainConfig's).
    train_setting_arguments(
        e,
        ["mc_states", "noise_sigmas", "device"],
        defaults={"mc_states": 0},
        notes={"noise_sigmas": "One report per sigma.", "device": "The checkpoint's policy is loaded on it."},
    )
    # The spelling of earlier releases, one sigma: kept working, not shown.
    e.add_argument("--noise-sigma", dest="noise_sigmas", type=parse_sigmas, help=argparse.SUPPRESS)
    add_json_flag(e, "the report")
    e.set_defaults(func=cmd_eval)


def cmd_train(args: argparse.Namespace) -> int:
    from a2pr_core.data import DatasetError, DatasetNotFound, load_dataset
    from a2pr_core.envs.tasks import parse_task
    from a2pr_core.training import Trainer

    try:
        cfg = TrainConfig(**config_values(args, dataclasses.fields(TrainConfig)))
    except ConfigError as exc:
        print(f"a2pr train: {exc}", file=sys.stderr)
        return 2
    if args.seeds:
        return _train_seeds(args, cfg)
    out = args.out or Path("runs") / f"{cfg.algo}-{parse_task(cfg.task).name}-s{cfg.seed}"
    try:
        dataset = load_dataset(cfg.dataset_name, data_dir=args.data_dir, size=cfg.dataset_size or None, seed=0)
        trainer = Trainer(cfg, dataset, out, progress=not args.no_progress)
    except (DatasetError, DatasetNotFound, ValueError) as exc:
        print(f"a2pr train: {exc}", file=sys.stderr)
        return 2
    print(
        f"training {cfg.algo} on {dataset.metadata.get('source', cfg.dataset_name)} "
        f"({len(dataset)} transitions), env {trainer.env_id}, output {out}"
    )
    _report(trainer.run(), out)
    return 0


def _train_seeds(args: argparse.Namespace, cfg: TrainConfig) -> int:
    """``--seeds``: one process, stacked parameters, one ordinary run directory per seed."""
    from a2pr_core.data import DatasetError, DatasetNotFound, load_dataset
    from a2pr_core.envs.tasks import parse_task
    from a2pr_core.multiseed import MultiSeedTrainer

    base = args.out or Path("runs") / f"{cfg.algo}-{parse_task(cfg.task).name}"
    outs = [Path(f"{base}-s{seed}") for seed in args.seeds]
    try:
        dataset = load_dataset(cfg.dataset_name, data_dir=args.data_dir, size=cfg.dataset_size or None, seed=0)
        trainer = MultiSeedTrainer(cfg, args.seeds, dataset, outs, progress=not args.no_progress)
    except (DatasetError, DatasetNotFound, ValueError) as exc:
        print(f"a2pr train: {exc}", file=sys.stderr)
        return 2
    print(
        f"training {cfg.algo} seeds {args.seeds} stacked on {dataset.metadata.get('source', cfg.dataset_name)} "
        f"({len(dataset)} transitions), env {trainer.trainers[0].env_id}, outputs {', '.join(map(str, outs))}"
    )
    for seed, result, out in zip(args.seeds, trainer.run(), outs):
        print(f"seed {seed}:")
        _report(result, out)
    return 0


def _report(result: Any, out: Path) -> None:
    scores = result.score_history()
    if scores:
        last = [s for _, s in scores[-10:]]
        mean = sum(last) / len(last)
        se = (sum((x - mean) ** 2 for x in last) / max(len(last) - 1, 1)) ** 0.5 / math.sqrt(len(last))
        best_step, best = max(scores, key=lambda t: t[1])
        print(
            f"final normalized score: {scores[-1][1]:.1f} at step {scores[-1][0]} "
            f"(last {len(last)} evaluations: {mean:.1f} +- {se:.1f}; best {best:.1f} at step {best_step})"
        )
    values = [r for r in result.evaluations if r.kind == "value"]
    if values:
        m = values[-1].metrics
        print(
            f"value estimate {m['q_estimate_mean']:.2f} vs Monte-Carlo true {m['mc_true_mean']:.2f} "
            f"(error {m['value_error_mean']:+.2f})"
        )
    print(f"checkpoint: {result.checkpoint}")
    print(f"metrics: {out / 'metrics.jsonl'}, evaluations: {out / 'evals.jsonl'}")


def cmd_eval(args: argparse.Namespace) -> int:
    from a2pr_core.checkpoint import CheckpointError, load_checkpoint
    from a2pr_core.evaluation import evaluate_returns, monte_carlo_values, value_report

    try:
        ckpt = load_checkpoint(args.checkpoint, args.device)
    except CheckpointError as exc:
        print(f"a2pr eval: {exc}", file=sys.stderr)
        return 2
    seed = args.seed if args.seed is not None else int(ckpt.train_config.get("seed", 0))
    policy = ckpt.policy

    def returns(sigma: float) -> dict[str, float]:
        report = evaluate_returns(
            policy,
            ckpt.env_id,
            args.episodes,
            seed,
            ckpt.ref_min_score,
            ckpt.ref_max_score,
            step=ckpt.step,
            noise_sigma=sigma,
        )
        return dict(report.metrics)

    out: dict[str, Any] = {
        "checkpoint": str(args.checkpoint),
        "step": ckpt.step,
        "algo": ckpt.algo,
        "task": ckpt.task,
        "env_id": ckpt.env_id,
        **returns(0.0),
    }
    noisy = {sigma: returns(sigma) for sigma in args.noise_sigmas}
    if noisy:
        out["noisy"] = [{"noise_sigma": sigma, **metrics} for sigma, metrics in noisy.items()]
    if args.mc_states:
        v = value_report(ckpt.step, monte_carlo_values(policy, ckpt.env_id, ckpt.gamma, range(args.mc_states), seed))
        out.update(v.metrics)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(
            f"{ckpt.algo} {ckpt.task} step {ckpt.step}: normalized score {out['normalized_score']:.1f} "
            f"(return {out['mean_return']:.1f} +- {out['std_return']:.1f} over {args.episodes} episodes)"
        )
        for sigma, m in noisy.items():
            print(
                f"noise sigma {sigma:g}: normalized score {m['normalized_score']:.1f} "
                f"(return {m['mean_return']:.1f} +- {m['std_return']:.1f})"
            )
        if args.mc_states:
            print(
                f"value estimate {out['q_estimate_mean']:.2f} vs Monte-Carlo true {out['mc_true_mean']:.2f} "
                f"(error {out['value_error_mean']:+.2f})"
            )
    return 0
