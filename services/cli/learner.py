"""``a2pr learner serve``: run the gRPC learner service (and its /metrics endpoint)."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path

from a2pr_core.precision import MATMUL_PRECISIONS
from services.learner.streams import FINAL_RESULTS_WAIT_S

DEFAULT_PORT = 50051
DEFAULT_METRICS_PORT = 9101
DEFAULT_WEB_PORT = 8051


def default_root() -> Path:
    """``$A2PR_LEARNER_ROOT`` if set, else ``./runs/learner``."""
    return Path(os.environ.get("A2PR_LEARNER_ROOT", "runs/learner"))


def default_address() -> str:
    """``$A2PR_LEARNER`` if set, else ``127.0.0.1:50051``."""
    return os.environ.get("A2PR_LEARNER", f"127.0.0.1:{DEFAULT_PORT}")


def add_server_arguments(p: argparse.ArgumentParser) -> None:
    """The learner's options (shared with ``a2pr up``)."""
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default: 127.0.0.1)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"gRPC port (default: {DEFAULT_PORT}; 0 picks one)")
    p.add_argument(
        "--root",
        type=Path,
        default=None,
        help="runs, registry and telemetry (default: $A2PR_LEARNER_ROOT or ./runs/learner)",
    )
    p.add_argument(
        "--data-dir",
        type=Path,
        default=None,
        help="datasets the learner may train on (default: $A2PR_DATA_DIR or ~/.cache/a2pr/datasets)",
    )
    p.add_argument(
        "--metrics-port",
        type=int,
        default=DEFAULT_METRICS_PORT,
        help=f"Prometheus /metrics port (default: {DEFAULT_METRICS_PORT}; -1 disables)",
    )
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
    p.add_argument(
        "--run-threads",
        action="store_true",
        help="train runs in threads of the learner process instead of one process per run (faster to "
        "start; serving then slows training, and a crash in a run takes the learner down)",
    )
    p.add_argument(
        "--final-results-wait",
        type=float,
        default=FINAL_RESULTS_WAIT_S,
        metavar="SECONDS",
        help="how long after a run ends its WatchRun streams wait for the final checkpoint's results "
        "from the evaluator following it (default: %(default)g; docs/service.md)",
    )
    p.add_argument("--device", default="cpu", help="torch device every run trains on: cpu (default), cuda, cuda:N")
    p.add_argument(
        "--matmul-precision",
        default="highest",
        choices=MATMUL_PRECISIONS,
        help="float32 matmul precision of every run: highest (default, exact), high (TF32 on CUDA), "
        "medium (also bfloat16 on CPUs with AMX); see docs/performance.md 'Reduced-precision matmuls'",
    )
    from services.security.cli import add_server_security_arguments
    from services.security.connections import add_connection_arguments

    add_server_security_arguments(p)
    add_connection_arguments(p)


def start_server(args: argparse.Namespace):  # -> services.learner.server.LearnerServer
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
        server = start_server(args)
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
        "SIGINT/SIGTERM stop it gracefully.",
    )
    add_server_arguments(serve)
    serve.set_defaults(func=cmd_serve)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
