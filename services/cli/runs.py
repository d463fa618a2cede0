"""``a2pr submit``, ``a2pr watch RUN`` and ``a2pr runs list|show|stop|export``: the learner's
client side (export reads the run's MCAP files from the learner's root directly)."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from services.cli.options import (
    add_config_arguments,
    add_json_flag,
    add_learner_client,
    add_learner_root,
    config_values,
    default_learner_root,
)


def _api_fields() -> list:
    from a2pr_core.config import TrainConfig

    return TrainConfig.api_fields()


def add_spec_arguments(p: argparse.ArgumentParser, defaults: dict[str, Any] | None = None) -> None:
    """StartTraining's fields as options (shared with ``a2pr up``), generated from TrainConfig.

    ``algo``, ``task`` and ``steps`` are sent as given or defaulted here; the other settings
    are left out of the request unless given, so the learner applies TrainConfig's defaults.
    """
    from a2pr_core.config import TrainConfig

    sent = ("algo", "task", "steps", "dataset", "noise_sigmas", "overrides")
    server = [f.name for f in _api_fields() if f.name not in sent]
    add_config_arguments(p, _api_fields(), defaults, server_defaults=server, config_cls=TrainConfig, api=True)
    p.add_argument(
        "--evaluate-in-learner",
        action="store_true",
        help="also evaluate inside the learner's training thread (without evaluators)",
    )


def spec_from_args(args: argparse.Namespace):  # -> services.records.TrainingSpec
    from services.records import TrainingSpec, spec_field

    values = {spec_field(name): value for name, value in config_values(args, _api_fields()).items()}
    return TrainingSpec(**values, evaluate_in_learner=args.evaluate_in_learner)


def _client(args: argparse.Namespace):
    from services.learner.client import LearnerClient

    return LearnerClient(
        args.learner, tls_ca=getattr(args, "tls_ca", None), token_file=getattr(args, "token_file", None)
    )


def _rpc_error(exc: Exception) -> int:
    import grpc

    if isinstance(exc, grpc.RpcError):
        print(f"a2pr: {exc.code().name}: {exc.details()}", file=sys.stderr)
        return 1
    raise exc


def _fmt(value: float | None, spec: str = ".1f") -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


class ProgressPrinter:
    """One line per progress report or evaluation: steps/s, latest score and value error."""

    def __init__(self, out: Any = None) -> None:
        self.out = out if out is not None else sys.stdout
        self.score: tuple[int, float | None] | None = None
        self.value_error: tuple[int, float | None] | None = None
        self.noisy: dict[float, float | None] = {}

    def show(self, event: Any) -> None:
        from services.records import EvalKind

        if event.run is not None:
            r = event.run
            line = f"run {r.run_id}: {r.state.value}  step {r.step}/{r.total_steps}"
            if r.error:
                line += f"  error: {r.error}"
            print(line, file=self.out, flush=True)
        elif event.progress is not None:
            p = event.progress
            pct = 100.0 * p.step / p.total_steps if p.total_steps else 0.0
            parts = [f"step {p.step:>8}/{p.total_steps} ({pct:5.1f}%)", f"{p.steps_per_second:7.1f} steps/s"]
            if self.score is not None:
                parts.append(f"score {_fmt(self.score[1])} @{self.score[0]}")
            if self.value_error is not None:
                parts.append(f"Q err {_fmt(self.value_error[1], '+.2f')} @{self.value_error[0]}")
            losses = {k: v for k, v in p.metrics.items() if k.endswith("_loss")}
            if losses:
                parts.append(" ".join(f"{k} {v:.3g}" for k, v in sorted(losses.items())))
            print("  ".join(parts), file=self.out, flush=True)
        elif event.checkpoint is not None:
            c = event.checkpoint
            print(f"checkpoint {c.step} ({c.size_bytes / 1e6:.1f} MB)", file=self.out, flush=True)
        elif event.evaluation is not None:
            e = event.evaluation
            if e.kind is EvalKind.RETURNS:
                self.score = (e.step, e.normalized_score)
                print(
                    f"eval @{e.step}: normalized score {_fmt(e.normalized_score)} "
                    f"(return {_fmt(e.mean_return)}, {e.episodes} episodes)",
                    file=self.out,
                    flush=True,
                )
            elif e.kind is EvalKind.VALUE:
                self.value_error = (e.step, e.value_error_mean)
                print(
                    f"eval @{e.step}: Q estimate {_fmt(e.q_estimate_mean, '.2f')} vs Monte-Carlo "
                    f"{_fmt(e.mc_true_mean, '.2f')} (error {_fmt(e.value_error_mean, '+.2f')})",
                    file=self.out,
                    flush=True,
                )
            else:
                print(
                    f"eval @{e.step}: noisy sigma={e.noise_sigma:g} score {_fmt(e.normalized_score)}",
                    file=self.out,
                    flush=True,
                )
        if event.dropped_events:
            print(f"({event.dropped_events} events dropped: this terminal reads too slowly)", file=self.out)


def watch_run(client: Any, run_id: str, include_history: bool = True) -> Any:
    """Print the run's events until it ends; returns the final RunInfo."""
    printer = ProgressPrinter()
    last = None
    for event in client.watch(run_id, include_history=include_history):
        printer.show(event)
        if event.run is not None:
            last = event.run
    return client.get(run_id) if last is None or not last.state.ended else last


def cmd_submit(args: argparse.Namespace) -> int:
    with _client(args) as client:
        try:
            run = client.start_training(spec_from_args(args))
        except Exception as exc:
            return _rpc_error(exc)
        print(run.run_id, flush=True)
        if args.watch:
            try:
                final = watch_run(client, run.run_id)
            except Exception as exc:
                return _rpc_error(exc)
            return 0 if final.state.value == "completed" else 1
    return 0


def cmd_watch(args: argparse.Namespace) -> int:
    with _client(args) as client:
        try:
            final = watch_run(client, args.run)
        except Exception as exc:
            return _rpc_error(exc)
    return 0 if final.state.value in ("completed", "running") else 1


def cmd_list(args: argparse.Namespace) -> int:
    with _client(args) as client:
        try:
            runs = client.list()
        except Exception as exc:
            return _rpc_error(exc)
    if args.json:
        from google.protobuf import json_format

        from services import serde

        print(json.dumps([json_format.MessageToDict(serde.run_to_proto(r)) for r in runs], indent=2))
        return 0
    print(f"{'RUN':<48} {'STATE':<11} {'STEP':>17} {'SCORE':>7} {'Q ERR':>8}  CREATED")
    for r in runs:
        score = next((e.normalized_score for e in r.latest_evaluations if e.kind.value == "returns"), None)
        err = next((e.value_error_mean for e in r.latest_evaluations if e.kind.value == "value"), None)
        created = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(r.created_at))
        print(
            f"{r.run_id:<48} {r.state.value:<11} {f'{r.step}/{r.total_steps}':>17} {_fmt(score):>7} "
            f"{_fmt(err, '+.2f'):>8}  {created}"
        )
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from google.protobuf import json_format

    from services import serde

    with _client(args) as client:
        try:
            run = client.get(args.run)
        except Exception as exc:
            return _rpc_error(exc)
    print(json.dumps(json_format.MessageToDict(serde.run_to_proto(run)), indent=2))
    return 0


def cmd_evals(args: argparse.Namespace) -> int:
    with _client(args) as client:
        try:
            results, skipped = client.evaluations(args.run, from_step=args.from_step)
        except Exception as exc:
            return _rpc_error(exc)
    if args.json:
        for r in results:
            print(json.dumps(r.to_dict()))
        print(json.dumps({"skipped_steps": skipped}))
        return 0
    print(
        f"{'step':>9} {'kind':<8} {'sigma':>5} {'episodes':>8} {'score':>8} {'return':>10} {'Q est':>8} "
        f"{'MC true':>8} {'Q err':>8}  evaluator"
    )
    for r in results:
        print(
            f"{r.step:>9} {r.kind.value:<8} {r.noise_sigma:>5g} {r.episodes:>8} {_fmt(r.normalized_score, '.2f'):>8} "
            f"{_fmt(r.mean_return, '.2f'):>10} {_fmt(r.q_estimate_mean, '.2f'):>8} {_fmt(r.mc_true_mean, '.2f'):>8} "
            f"{_fmt(r.value_error_mean, '.2f'):>8}  {r.evaluator}"
        )
    if skipped:
        print(f"skipped checkpoints: {', '.join(map(str, skipped))}")
    return 0


def cmd_stop(args: argparse.Namespace) -> int:
    with _client(args) as client:
        try:
            run = client.stop(args.run)
        except Exception as exc:
            return _rpc_error(exc)
    print(f"stopping {run.run_id} (state {run.state.value}, step {run.step})")
    return 0


EXPORT_FORMATS = ("csv", "tensorboard")


def cmd_export(args: argparse.Namespace) -> int:
    from services.telemetry.export import export_csv
    from services.telemetry.mcap_sink import segment_paths

    if args.format is None:
        print(f"a2pr runs export: --format: expected one of {', '.join(EXPORT_FORMATS)}", file=sys.stderr)
        return 2
    root = args.root or default_learner_root()
    run_dir = Path(root) / "runs" / args.run
    if "/" in args.run or ".." in args.run or not segment_paths(run_dir):
        print(f"a2pr runs export: no MCAP files for run {args.run!r} under {root}/runs", file=sys.stderr)
        return 1
    topics = args.topic or None
    if args.format == "tensorboard":
        from services.telemetry.tensorboard_sink import export_tensorboard

        log_dir = args.out if args.out is not None else Path("runs") / "tensorboard"
        scalars = export_tensorboard(run_dir, log_dir, topics)
        print(f"wrote {scalars} scalars to {log_dir / args.run} (tensorboard --logdir {log_dir})", file=sys.stderr)
        return 0
    if args.out is None or str(args.out) == "-":
        rows = export_csv(run_dir, sys.stdout, topics)
    else:
        with open(args.out, "w", newline="") as fh:
            rows = export_csv(run_dir, fh, topics)
        print(f"wrote {rows} rows to {args.out}", file=sys.stderr)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    submit = sub.add_parser(
        "submit",
        help="start a training run on the learner (StartTraining)",
        description="Start a run on a learner; prints its id (and its progress with --watch).",
    )
    add_learner_client(submit)
    add_spec_arguments(submit)
    submit.add_argument("--watch", action="store_true", help="then watch it until it ends")
    submit.set_defaults(func=cmd_submit)

    watch = sub.add_parser("watch", help="live progress of a run: steps/s, latest score, value error")
    add_learner_client(watch)
    watch.add_argument("run", help="run id")
    watch.set_defaults(func=cmd_watch)

    runs = sub.add_parser("runs", help="list, show, stop and export the learner's runs")
    runs_sub = runs.add_subparsers(dest="runs_command", metavar="COMMAND")
    ls = runs_sub.add_parser("list", help="every run, newest first")
    add_learner_client(ls)
    add_json_flag(ls, "the runs")
    ls.set_defaults(func=cmd_list)
    show = runs_sub.add_parser("show", help="one run as JSON")
    add_learner_client(show)
    show.add_argument("run", help="run id")
    show.set_defaults(func=cmd_show)
    evals = runs_sub.add_parser("evals", help="a run's recorded evaluation results, a table by step (ListEvaluations)")
    add_learner_client(evals)
    evals.add_argument("run", help="run id")
    evals.add_argument("--from-step", type=int, default=0, help="only checkpoints with step >= this")
    add_json_flag(evals, "one object per result, then the skipped steps,")
    evals.set_defaults(func=cmd_evals)
    stop = runs_sub.add_parser("stop", help="stop a run after its current step (it checkpoints)")
    add_learner_client(stop)
    stop.add_argument("run", help="run id")
    stop.set_defaults(func=cmd_stop)
    export = runs_sub.add_parser(
        "export",
        help="a run's MCAP telemetry as CSV or TensorBoard event files (read from the learner's root)",
        description="Reads the run's MCAP segments from the learner's root (no server needed). "
        "--format csv: one row per message; --format tensorboard: its training and evaluation "
        "scalars as a TensorBoard event file under OUT/RUN_ID (tensorboard --logdir OUT).",
    )
    export.add_argument("run", help="run id")
    export.add_argument(
        "--format",
        choices=EXPORT_FORMATS,
        default=None,
        help="csv (a table) or tensorboard (an event file; needs a2pr[tensorboard]); required",
    )
    # The spelling of earlier releases (CSV was the only format): kept working, not shown.
    export.add_argument("--csv", dest="format", action="store_const", const="csv", help=argparse.SUPPRESS)
    add_learner_root(export)
    # --out: a CSV file or a TensorBoard log directory here, unlike the other commands' --out.
    export.add_argument(
        "--out",
        type=Path,
        default=None,
        help="csv: the output file (default: stdout); tensorboard: the log directory (default: runs/tensorboard)",
    )
    export.add_argument("--topic", action="append", default=[], help="only this topic (repeatable), e.g. /eval/returns")
    export.set_defaults(func=cmd_export)
    runs.set_defaults(func=lambda args: (runs.print_help(), 2)[1])
