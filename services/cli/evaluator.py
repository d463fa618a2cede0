"""``a2pr evaluator``: evaluate a learner's checkpoints on a pool of Ray actors."""

from __future__ import annotations

import argparse
import sys
import threading

from services.cli.options import (
    DEFAULT_EVALUATOR_METRICS_PORT,
    add_data_dir,
    add_evaluator_actors,
    add_learner_address,
    add_metrics_port,
    add_ray_address,
)

DEFAULT_METRICS_PORT = DEFAULT_EVALUATOR_METRICS_PORT  # the name this module has long exported


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluator",
        help="evaluate a learner's checkpoints on Ray actors and report the results",
        description="Follow the learner's active runs (StreamCheckpoints), evaluate every scheduled "
        "checkpoint on a pool of Ray actors (returns and normalized score, Monte-Carlo true Q against the "
        "critic, noisy-state scores per sigma) and report the results (ReportEvaluation). Falls behind "
        "gracefully: moves to the newest checkpoint, records the skipped ones, always evaluates the final "
        "one. SIGINT/SIGTERM stop it.",
    )
    add_learner_address(p)
    add_ray_address(p)
    add_evaluator_actors(p)
    add_metrics_port(p, DEFAULT_METRICS_PORT)
    p.add_argument("--metrics-host", default="127.0.0.1", help="address of /metrics (default: 127.0.0.1)")
    p.add_argument(
        "--run",
        dest="runs",
        action="append",
        default=None,
        metavar="RUN_ID",
        help="follow only this run (repeatable); default: every active run",
    )
    # Its own help: optional here, and what the evaluator does without it is the point.
    add_data_dir(
        p,
        help="datasets, for Monte-Carlo returns from dataset states (qpos/qvel); without it only "
        "initial states are used unless the learner's dataset path is readable here",
    )
    p.add_argument("--max-steps", type=int, default=None, help="cut every rollout after N steps (smoke tests)")
    p.set_defaults(func=cmd_evaluator)


def cmd_evaluator(args: argparse.Namespace) -> int:
    from services.cli.learner import install_stop_signals
    from services.evaluator.driver import run_evaluator

    if args.actors < 1:
        print(f"a2pr evaluator: --actors expects an integer >= 1, got {args.actors}", file=sys.stderr)
        return 2
    stop = threading.Event()
    restore = install_stop_signals(stop)

    def ready(driver: object) -> None:
        url = getattr(driver, "metrics_url", None)
        print(
            f"evaluator: {args.actors} Ray actor(s), learner {args.learner}" + (f", metrics at {url}" if url else ""),
            flush=True,
        )

    try:
        run_evaluator(
            args.learner,
            ray_address=args.ray_address,
            num_actors=args.actors,
            metrics_port=None if args.metrics_port < 0 else args.metrics_port,
            metrics_host=args.metrics_host,
            stop_event=stop,
            runs=args.runs,
            max_steps=args.max_steps,
            data_dir=args.data_dir,
            on_ready=ready,
        )
    except OSError as exc:
        print(f"a2pr evaluator: {exc}", file=sys.stderr)
        return 1
    finally:
        restore()
    return 0
