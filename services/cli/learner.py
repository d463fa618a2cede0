"""``a2pr learner serve``: run the gRPC learner service (and its /metrics endpoint)."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path

from services.cli.options import (
    DEFAULT_LEARNER_METRICS_PORT,
    DEFAULT_LEARNER_PORT,
    add_data_dir,
    add_learner_root,
    add_metrics_port,
    add_ray_address,
    add_run_threads,
    default_learner_address,
    default_learner_root,
    train_setting_arguments,
)
from services.learner.streams import FINAL_RESULTS_WAIT_S

# The names this module has long exported (services.cli.runs, tests/deploy): defined in options.
DEFAULT_PORT = DEFAULT_LEARNER_PORT
DEFAULT_METRICS_PORT = DEFAULT_LEARNER_METRICS_PORT
default_address = default_learner_address
default_root = default_learner_root
DEFAULT_WEB_PORT = 8051


def add_server_arguments(p: argparse.ArgumentParser) -> None:
    """The learner's options (shared with ``a2pr up``)."""
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default: 127.0.0.1)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"gRPC port (default: {DEFAULT_PORT}; 0 picks one)")
    add_learner_root(p)
    add_data_dir(p, note="the datasets the learner may train on")
    add_metrics_port(p, DEFAULT_METRICS_PORT)
    p.add_argument(
        "--web-port",
        type=int,
        default=None,
        help=f"the console and the Learner API over the Connect protocol, for browsers (default: {DEFAULT_WEB_PORT}, "
        "or a free port when --port is 0; -1 disables); same host, TLS and tokens as the gRPC port",
    )
    p.add_argument(
        "--web-cors-origin",
        action="append",
        default=[],
        metavar="ORIGIN",
        help="an origin (https://dash.example:3000) whose pages may call the web port's API; repeatable "
        "(default: none, only the console's own page)",
    )
    p.add_argument("--max-runs", type=int, default=4, help="most runs training at once (default: 4)")
    p.add_argument("--no-resume", action="store_true", help="do not resume runs interrupted by a previous shutdown")
    p.add_argument("--no-mcap", action="store_true", help="do not write MCAP telemetry files")
    p.add_argument(
        "--tensorboard-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="also write each run's training and evaluation scalars as TensorBoard event files under "
        "DIR/RUN_ID (`tensorboard --logdir DIR`; needs the tensorboard extra; default: none)",
    )
    add_run_threads(p)
    p.add_argument(
        "--final-results-wait",
        type=float,
        default=FINAL_RESULTS_WAIT_S,
        metavar="SECONDS",
        help="how long after a run ends its WatchRun streams wait for the final checkpoint's results "
        "from the evaluator following it (default: %(default)g; docs/service.md)",
    )
    # TrainConfig's process settings, here for every run the learner trains (as a2pr train has them).
    train_setting_arguments(
        p,
        ["device", "matmul_precision"],
        notes={"device": "Every run trains on it.", "matmul_precision": "Of every run."},
    )
    from services.security.cli import add_server_security_arguments
    from services.security.connections import add_connection_arguments

    add_server_security_arguments(p)
    add_connection_arguments(p)


def start_server(args: argparse.Namespace, ray_address: str | None = None):  # -> LearnerServer
    """The learner ``args`` describe; ``ray_address``: its runs train in Ray actors on that cluster."""
    from services.learner.server import serve
    from services.security.cli import server_security
    from services.security.connections import connection_limits_from_args

    interceptors, credentials = server_security(args)  # refuses an open non-loopback bind
    tls_cert, tls_key = getattr(args, "tls_cert", None), getattr(args, "tls_key", None)
    return serve(
        port=args.port,
        root_dir=args.root or default_root(),
        host=args.host,
        metrics_port=None if args.metrics_port < 0 else args.metrics_port,
        data_dir=args.data_dir,
        max_active_runs=args.max_runs,
        resume=not args.no_resume,
        mcap=not args.no_mcap,
        interceptors=interceptors,
        server_credentials=credentials,
        device=args.device,
        matmul_precision=args.matmul_precision,
        run_processes=not args.run_threads,
        final_results_wait_s=args.final_results_wait,
        connection_limits=connection_limits_from_args(args),
        web_port=web_port(args),
        web_cors_origins=getattr(args, "web_cors_origin", None) or (),
        web_tls=(tls_cert, tls_key, getattr(args, "tls_client_ca", None)) if tls_cert and tls_key else None,
        tensorboard_dir=args.tensorboard_dir,
        ray_address=ray_address,
    )


def web_port(args: argparse.Namespace) -> int | None:
    """The web port to serve: ``--web-port``, else 8051 (a free one when ``--port`` is 0, as tests and
    several learners on one machine ask); None for -1."""
    port = getattr(args, "web_port", None)
    if port is None:
        return 0 if args.port == 0 else DEFAULT_WEB_PORT
    return None if port < 0 else port


def install_stop_signals(stop: threading.Event) -> Callable[[], None]:
    """SIGINT and SIGTERM set ``stop`` (graceful shutdown: runs checkpoint and become INTERRUPTED).

    Returns a function that restores the previous handlers. Outside the main thread (signals
    cannot be installed there) it does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum: int, frame: object) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}

    def restore() -> None:
        for sig, old in previous.items():
            signal.signal(sig, old)

    return restore


def cmd_serve(args: argparse.Namespace) -> int:
    try:
        server = start_server(args, ray_address=args.ray_address)
    except (OSError, ValueError) as exc:  # ValueError: a refused TLS/token/bind setting
        print(f"a2pr learner: {exc}", file=sys.stderr)
        return 1
    print(f"learner listening on {server.address}  (root {server.handler.root_dir})", flush=True)
    if server.metrics_url:
        print(f"metrics at {server.metrics_url}", flush=True)
    if server.web_url:
        print(f"console at {server.web_url}", flush=True)
    stop = threading.Event()
    restore = install_stop_signals(stop)
    try:
        server.wait(stop)
    finally:
        print("shutting down: stopping runs (they resume on the next start)...", flush=True)
        server.stop()
        restore()
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("learner", help="the gRPC learner service")
    learner_sub = p.add_subparsers(dest="learner_command", metavar="COMMAND")
    serve = learner_sub.add_parser(
        "serve",
        help="serve the a2pr.v1.Learner API (health, reflection, /metrics)",
        description="Serve the learner: StartTraining runs each train in their own process under --root "
        "(supervised: a run whose process dies becomes FAILED with the reason); "
        "checkpoints stream to evaluators; MCAP per run; Prometheus on --metrics-port. "
        "With --ray-address each run trains in a Ray actor on that cluster instead (one CPU, a GPU with "
        "--device cuda; --root must be storage every node shares, at the same path), started again from "
        "its newest checkpoint when its node is lost; without it no Ray is started. "
        "SIGINT/SIGTERM stop it gracefully.",
    )
    add_server_arguments(serve)
    add_ray_address(serve, without="no Ray: every run trains on this host")
    serve.set_defaults(func=cmd_serve)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
