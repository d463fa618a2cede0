"""``a2pr up``: the whole system on one machine, in one command.

Starts the learner (gRPC on 127.0.0.1, /metrics, MCAP per run), a local Ray with the
evaluator's actor pool (``services.evaluator.driver.run_evaluator``, its own /metrics), submits
an A2PR run on a small dataset the factory makes if missing (the multiple-target maze by
default), shows its live progress until it ends, prints where the MCAP file and the metrics
are, and stays up until Ctrl-C (``--exit-when-done`` to stop instead).
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from typing import Any

from services.cli import demo, prometheus_local
from services.cli.learner import add_server_arguments, install_stop_signals, start_server
from services.cli.options import (
    DEFAULT_EVALUATOR_METRICS_PORT,
    add_evaluator_actors,
    add_metrics_port,
    add_ray_address,
)
from services.cli.runs import add_spec_arguments, spec_from_args, watch_run

log = logging.getLogger(__name__)

UP_DEFAULTS: dict[str, Any] = {
    "algo": "a2pr",
    "task": "maze",  # the dataset defaults to the task's name: the factory makes "maze" if missing
    "steps": 20_000,
    "checkpoint_every": 2_000,
    "eval_every": 2_000,
    "log_every": 200,
    "eval_episodes": 5,
    "mc_states": 5,
    "noise_sigmas": [0.1],
}


def _start_evaluator(
    args: argparse.Namespace, address: str, stop: threading.Event, urls: list[str], following: threading.Event
) -> threading.Thread | None:
    """Start Ray and the evaluator's thread; ``following`` is set once the evaluator follows the
    learner (its actors up, or its wait for them over)."""
    try:
        from services.evaluator.driver import run_evaluator
        from services.evaluator.pool import init_ray
    except ImportError as exc:
        print(f"evaluator not available ({exc}); the run evaluates inside the learner", flush=True)
        return None
    # Ray starts here, in the main thread, so that init_ray puts up's SIGINT/SIGTERM handlers
    # back (ray.init in the evaluator's thread would leave Ray's exit-15 handler and crash dump).
    try:
        init_ray(args.ray_address, num_cpus=None if args.ray_address else args.evaluators)
    except (RuntimeError, ConnectionError, ValueError) as exc:
        print(f"evaluator not started ({exc}); the run evaluates inside the learner", flush=True)
        return None

    def ready(driver: Any) -> None:
        url = getattr(driver, "metrics_url", None)
        if url:
            urls.append(url)
        print(f"evaluator {args.evaluators} Ray actor(s)" + (f"; metrics {url}" if url else ""), flush=True)
        following.set()

    def target() -> None:
        try:
            run_evaluator(
                address,
                ray_address=args.ray_address,
                num_actors=args.evaluators,
                metrics_port=None if args.evaluator_metrics_port < 0 else args.evaluator_metrics_port,
                stop_event=stop,
                on_ready=ready,
                data_dir=args.data_dir,  # dataset states for Monte-Carlo values from qpos/qvel
            )
        except Exception:
            log.exception("the evaluator stopped with an error")

    thread = threading.Thread(target=target, name="a2pr-evaluator", daemon=True)
    thread.start()
    return thread


def cmd_up(args: argparse.Namespace) -> int:
    from services.learner.client import LearnerClient

    try:
        compare = demo.compare_algorithms(args)
    except ValueError as exc:
        print(f"a2pr up: {exc}", file=sys.stderr)
        return 2
    try:
        server = start_server(args)
    except (OSError, ValueError) as exc:  # ValueError: a refused TLS/token/bind/device setting
        print(f"a2pr up: {exc}", file=sys.stderr)
        return 1
    stop = threading.Event()
    restore_signals = install_stop_signals(stop)
    print(f"learner   {server.address}  (root {server.handler.root_dir})", flush=True)
    if server.metrics_url:
        print(f"metrics   {server.metrics_url}", flush=True)
    if server.web_url:
        print(f"console   {server.web_url}", flush=True)
    evaluator = None
    evaluator_urls: list[str] = []
    following = threading.Event()
    if not args.no_evaluator:
        evaluator = _start_evaluator(args, server.address, stop, evaluator_urls, following)
    code = 0
    prometheus = None
    try:
        prometheus = prometheus_local.start_for_up(args, server)
        if not args.no_submit:
            spec = spec_from_args(args)
            if evaluator is None and not spec.evaluate_in_learner:
                from dataclasses import replace

                spec = replace(spec, evaluate_in_learner=True)
            if evaluator is not None:
                _wait_for_evaluator(evaluator, following, stop)
            with LearnerClient(server.address) as client:
                run = client.start_training(spec)
                print(
                    f"submitted {run.run_id} ({spec.algorithm} on {spec.dataset or spec.task}, "
                    f"{spec.steps} steps; the dataset is made first if missing)",
                    flush=True,
                )
                others = demo.submit(client, spec, compare, after=run.run_id, stop=stop)
                watcher = threading.Thread(
                    target=lambda: watch_run(client, run.run_id, include_history=False), daemon=True
                )
                watcher.start()
                while watcher.is_alive() and not stop.is_set():
                    watcher.join(0.5)
                if stop.is_set():
                    client.stop(run.run_id)
                if evaluator is not None and not stop.is_set():
                    _wait_for_final_evaluations(client, run.run_id, stop, timeout=args.final_eval_timeout)
                final = client.get(run.run_id)
            print(f"\nrun {final.run_id}: {final.state.value} at step {final.step}", flush=True)
            for e in final.latest_evaluations:
                what = {
                    "returns": f"score {e.normalized_score}",
                    "value": f"Q err {e.value_error_mean}",
                    "noisy": f"noisy sigma={e.noise_sigma:g} score {e.normalized_score}",
                }[e.kind.value]
                print(f"  latest @{e.step}: {what}")
            for f in final.mcap_files:
                print(
                    f"MCAP      {server.handler.root_dir / f}   (Foxglove, or: a2pr runs export {final.run_id} "
                    f"--format csv|tensorboard --root {server.handler.root_dir})"
                )
            if server.metrics_url:
                print(f"metrics   {server.metrics_url}  (learner)")
            for url in evaluator_urls:
                print(f"metrics   {url}  (evaluator)")
            code = 0 if final.state.value == "completed" else 1
            if others and not stop.is_set():
                with LearnerClient(server.address) as client:
                    demo.finish(
                        client,
                        server.handler,
                        [run.run_id] + [o.run_id for o in others],
                        stop,
                        args,
                        evaluating=evaluator is None or evaluator.is_alive(),
                        console_url=server.web_url,
                    )
        if not args.exit_when_done and not stop.is_set():
            print("up; Ctrl-C to stop", flush=True)
            server.wait(stop)
    finally:
        stop.set()
        prometheus_local.stop(prometheus)
        if evaluator is not None:
            evaluator.join(timeout=30)
            import ray

            ray.shutdown()  # started by _start_evaluator (run_evaluator leaves a Ray it did not start)
        server.stop()
        restore_signals()
    return code


def _wait_for_evaluator(evaluator: threading.Thread, following: threading.Event, stop: threading.Event) -> None:
    """Submit only once the evaluator follows the learner: its actors take a minute or two to
    start on a busy machine (each imports torch and MuJoCo), and a short run would otherwise be
    done before they are, its curve one point (the evaluator skips to the newest checkpoint)."""
    if following.is_set():
        return
    print("waiting for the evaluator's Ray actors to start before submitting ...", flush=True)
    started = time.monotonic()
    while not following.wait(0.5):
        if stop.is_set() or not evaluator.is_alive():  # Ctrl-C, or it failed (logged): go on without
            return
    print(f"evaluator ready after {time.monotonic() - started:.0f} s", flush=True)


def _wait_for_final_evaluations(client: Any, run_id: str, stop: threading.Event, timeout: float) -> None:
    """Give the evaluator time to report the final checkpoint's results."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not stop.is_set():
        run = client.get(run_id)
        if any(e.step == run.last_checkpoint_step for e in run.latest_evaluations if e.kind.value == "returns"):
            return
        time.sleep(1.0)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "up",
        help="learner + local Ray evaluators + metrics + MCAP, and a default A2PR run, in one command",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_server_arguments(p)
    add_spec_arguments(p, UP_DEFAULTS)
    prometheus_local.add_arguments(p)
    demo.add_arguments(p)
    # The evaluator's --actors and --metrics-port, renamed: up's own are the learner's.
    add_evaluator_actors(p, flag="--evaluators")
    add_ray_address(p)
    add_metrics_port(p, DEFAULT_EVALUATOR_METRICS_PORT, flag="--evaluator-metrics-port", whose="evaluator /metrics")
    p.add_argument("--no-evaluator", action="store_true", help="no Ray evaluators (the run evaluates in the learner)")
    p.add_argument("--no-submit", action="store_true", help="only start the services")
    p.add_argument("--exit-when-done", action="store_true", help="stop everything when the run ends")
    p.add_argument(
        "--final-eval-timeout",
        type=float,
        default=300.0,
        help="seconds to wait for the final checkpoint's evaluation (default: 300)",
    )
    p.set_defaults(func=cmd_up)
