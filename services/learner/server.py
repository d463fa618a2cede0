"""Assemble and run the learner: gRPC server (Learner, health, reflection v1 and v1alpha), the handler, the
Prometheus endpoint, and the web port (the Learner API over Connect for browsers, and the console).

``serve(...)`` returns a started ``LearnerServer``; ``a2pr learner serve`` calls it and waits.
Binds 127.0.0.1 unless told otherwise. Port 0 picks a free port (``server.port``).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence
from concurrent import futures
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from a2pr.v1 import learner_pb2, learner_pb2_grpc
from a2pr_core.precision import configure_matmul_precision
from services.learner.console.server import WebServer
from services.learner.handler import LearnerHandler
from services.learner.health import LearnerHealth
from services.learner.ray_runs import DEFAULT_MAX_RESTARTS, RayPlacement, connect_ray
from services.learner.reflection import enable_reflection
from services.learner.servicer import LearnerServicer
from services.learner.streams import FINAL_RESULTS_WAIT_S
from services.security.connections import DEFAULT_CONNECTION_LIMITS, ConnectionLimits
from services.security.limits import StreamLimitInterceptor
from services.security.tls import is_loopback
from services.telemetry.prometheus_sink import LearnerMetrics, MetricsServer

log = logging.getLogger(__name__)

SERVICE_NAME = learner_pb2.DESCRIPTOR.services_by_name["Learner"].full_name  # "a2pr.v1.Learner"
MAX_MESSAGE_BYTES = 4 * 1024 * 1024


#: How long stop() waits past its grace for gRPC to end every call.
STOP_WAIT_S = 30.0


@dataclass
class LearnerServer:
    """A running learner; ``stop()`` shuts everything down (runs become INTERRUPTED)."""

    grpc_server: grpc.Server
    handler: LearnerHandler
    health: LearnerHealth
    metrics_server: MetricsServer | None
    host: str
    port: int
    web_server: WebServer | None = None
    ray_connected: bool = False  # serve() joined a Ray cluster for its runs: stop() leaves it

    @property
    def web_url(self) -> str | None:
        """The console's address (the Connect API is below it), or None without a web port."""
        return self.web_server.url if self.web_server is not None else None

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    @property
    def metrics_url(self) -> str | None:
        return self.metrics_server.url if self.metrics_server is not None else None

    def stop(self, grace: float = 2.0) -> None:
        # Tell health watchers NOT_SERVING, but bounded: each send waits for its peer's flow
        # control, so a stream whose peer stopped reading (a stranger's, say) must not hold the
        # shutdown; grpc_server.stop cancels it below.
        notify = threading.Thread(target=self.health.enter_graceful_shutdown, name="a2pr-health-shutdown", daemon=True)
        notify.start()
        notify.join(timeout=1.0)
        self.handler.close()  # stops training threads and ends streams first
        if self.web_server is not None:
            self.web_server.stop()  # its streams ended with the handler's
        if not self.grpc_server.stop(grace).wait(grace + STOP_WAIT_S):
            # gRPC's serving thread did not finish its calls: say so and go on, rather than
            # hang the process that stops us (its threads are daemons).
            log.error("the gRPC server on %s did not stop within %.0f s", self.address, grace + STOP_WAIT_S)
        notify.join(timeout=grace)
        if self.metrics_server is not None:
            self.metrics_server.close()
        if self.ray_connected:
            from services.learner.ray_runs import disconnect_ray

            disconnect_ray()

    def wait(self, stop_event: threading.Event | None = None) -> None:
        """Block until the gRPC server terminates (or ``stop_event`` is set)."""
        if stop_event is None:
            self.grpc_server.wait_for_termination()
            return
        while not stop_event.wait(0.5):
            if not self.grpc_server.wait_for_termination(timeout=0):  # True means "timed out"
                return


def serve(
    port: int = 50051,
    root_dir: Path | str = "runs",
    host: str = "127.0.0.1",
    metrics_port: int | None = 9101,
    metrics_host: str | None = None,
    data_dir: Path | str | None = None,
    max_active_runs: int = 4,
    max_workers: int = 32,
    max_public_streams: int = 32,
    resume: bool = True,
    mcap: bool = True,
    make_missing_datasets: bool = True,
    trainer_factory: Callable[..., Any] | None = None,
    interceptors: Sequence[grpc.ServerInterceptor] = (),
    server_credentials: grpc.ServerCredentials | None = None,
    device: str = "cpu",
    matmul_precision: str = "highest",
    run_processes: bool = False,
    final_results_wait_s: float = FINAL_RESULTS_WAIT_S,
    connection_limits: ConnectionLimits = DEFAULT_CONNECTION_LIMITS,
    finished_telemetry_keep: int = 20,
    web_port: int | None = None,
    web_cors_origins: Sequence[str] = (),
    web_tls: tuple[str, str, str | None] | None = None,
    tensorboard_dir: Path | str | None = None,
    ray_address: str | None = None,
    ray_run_restarts: int = DEFAULT_MAX_RESTARTS,
) -> LearnerServer:
    """Start the learner on ``host:port`` with runs under ``root_dir``; ``metrics_port=None``
    disables the Prometheus endpoint (0 picks a free port). Resumes INTERRUPTED runs.

    ``interceptors`` (e.g. a bearer-token check) run before every RPC, then the stream caps
    (``services.security.limits``): ``max_workers - 8`` streams that hold a server thread, and
    ``max_public_streams`` Health.Watch streams (no thread, no token needed); with
    ``server_credentials`` (``grpc.ssl_server_credentials(...)``) the port speaks TLS only.
    ``run_processes``: each run trains in a process of its own, supervised by this one (what
    ``a2pr learner serve`` and ``a2pr up`` do); otherwise in a thread of this process.
    ``final_results_wait_s``: how long after a run ends WatchRun waits for the final results of
    the evaluator following it (docs/service.md). ``connection_limits``: how long a connection
    that does nothing is kept (handshake, idle, age, keepalive; ``services.security.connections``).
    ``finished_telemetry_keep``: how many ended runs keep their telemetry open (MCAP file,
    Prometheus series; docs/reliability.md, "Series of finished runs").
    ``web_port`` (None: none; 0 picks one): the web port on ``host``, serving the Learner API over
    the Connect protocol through the same interceptors, stream caps and servicer as the gRPC port
    (``services.learner.connect``) and the console (``services.learner.console``); ``web_tls`` (cert, key,
    client CA or None) makes it HTTPS; ``web_cors_origins``: other origins whose pages may call it.
    ``tensorboard_dir``: each run's training and evaluation scalars also go to TensorBoard event
    files under ``tensorboard_dir/RUN_ID`` (the ``tensorboard`` extra; ``tensorboard --logdir``).
    ``ray_address``: each run trains in a Ray actor on that cluster (``services.learner.ray_runs``:
    one CPU, and a GPU with a cuda ``device``, on any node; ``root_dir`` must be storage every node
    shares, at the same path), started again from its newest checkpoint when it dies, at most
    ``ray_run_restarts`` times; it overrides ``run_processes``. None: runs train on this host.
    """
    import torch

    if ray_run_restarts < 0:
        raise ValueError(f"ray_run_restarts: expected a value >= 0, got {ray_run_restarts}")
    # On a cluster the runs' GPUs are the nodes', not necessarily this host's.
    if device.startswith("cuda") and not ray_address and not torch.cuda.is_available():
        raise ValueError(f"device: {device!r} requested but CUDA is not available")
    torch.set_num_threads(1)  # process-wide: every training thread uses one intra-op thread
    configure_matmul_precision(matmul_precision)  # process-wide too: every run gets it
    metrics = LearnerMetrics()
    max_streams = max(1, max_workers - 8)  # streams hold a thread each: keep some for unary calls
    stream_limits = StreamLimitInterceptor(max_streams, max_public_streams)  # one count for both ports
    handler = LearnerHandler(
        Path(root_dir),
        data_dir=Path(data_dir) if data_dir is not None else None,
        metrics=metrics,
        max_active_runs=max_active_runs,
        mcap=mcap,
        make_missing_datasets=make_missing_datasets,
        trainer_factory=trainer_factory,
        max_streams=max_streams,
        device=device,
        matmul_precision=matmul_precision,
        run_processes=run_processes,
        final_results_wait_s=final_results_wait_s,
        finished_telemetry_keep=finished_telemetry_keep,
        tensorboard_dir=Path(tensorboard_dir) if tensorboard_dir is not None else None,
        ray_placement=RayPlacement.for_device(ray_address, device, ray_run_restarts) if ray_address else None,
    )
    if tensorboard_dir is not None:
        from a2pr_core.extras import require

        require("tensorboard", "--tensorboard-dir")  # at start, not at the first run
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=max_workers, thread_name_prefix="a2pr-grpc"),
        options=[
            ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
            *connection_limits.grpc_options(),
        ],
        maximum_concurrent_rpcs=max_workers * 4,
        interceptors=[*interceptors, stream_limits],
    )
    servicer = LearnerServicer(handler)
    learner_pb2_grpc.add_LearnerServicer_to_server(servicer, server)
    health_servicer = LearnerHealth()  # grpc_health's servicer, without its Watch deadlock
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    enable_reflection((SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name), server)
    if server_credentials is not None:
        bound = server.add_secure_port(f"{host}:{port}", server_credentials)
    else:
        bound = server.add_insecure_port(f"{host}:{port}")
    if bound == 0:
        handler.close()
        raise OSError(f"cannot listen on {host}:{port}")
    metrics_server = None
    if metrics_port is not None:
        try:
            metrics_server = MetricsServer(metrics.registry, metrics_host or host, metrics_port)
        except OSError:
            handler.close()
            raise
    web_server = None
    if web_port is not None:
        try:
            web_server = _start_web(
                handler,
                servicer,
                [*interceptors, stream_limits],
                host,
                web_port,
                max_workers,
                web_cors_origins,
                web_tls,
            )
        except OSError:
            handler.close()
            if metrics_server is not None:
                metrics_server.close()
            raise
    ray_connected = False
    if ray_address:
        try:
            ray_connected = connect_ray(ray_address)  # before resuming runs, which start actors
        except ConnectionError:
            handler.close()
            if web_server is not None:
                web_server.stop()
            if metrics_server is not None:
                metrics_server.close()
            raise
        log.info("runs train in Ray actors on the cluster at %s", ray_address)
    server.start()
    for name in ("", SERVICE_NAME):
        health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    if resume:
        resumed = handler.resume_interrupted()
        if resumed:
            log.info("resumed %d interrupted run(s): %s", len(resumed), ", ".join(resumed))
    log.info("learner listening on %s:%d (root %s)", host, bound, handler.root_dir)
    if metrics_server is not None:
        log.info("learner metrics at %s", metrics_server.url)
    if web_server is not None:
        log.info("learner console and Connect API at %s", web_server.url)
    return LearnerServer(server, handler, health_servicer, metrics_server, host, bound, web_server, ray_connected)


def _start_web(
    handler: LearnerHandler,
    servicer: LearnerServicer,
    interceptors: Sequence[grpc.ServerInterceptor],
    host: str,
    port: int,
    threads: int,
    cors_origins: Sequence[str],
    tls: tuple[str, str, str | None] | None,
) -> WebServer:
    """The web port: the Connect API over the gRPC server's own handlers, and the console."""
    from services.learner.connect import GrpcBridge, connect_application
    from services.learner.console.app import ConsoleApp
    from services.learner.console.schema import run_schema

    bridge = GrpcBridge(servicer, interceptors)
    app = ConsoleApp(
        connect_application(bridge, MAX_MESSAGE_BYTES),
        bridge,
        handler.root_dir,
        handler.run_dir,
        run_schema(),
        loopback_only=is_loopback(host),
        cors_origins=cors_origins,
    )
    # As many threads as the gRPC server: its streams share the gRPC port's cap (max_streams),
    # so unary calls keep max_workers - max_streams threads here too.
    return WebServer(app, host, port, threads, MAX_MESSAGE_BYTES, tls)
