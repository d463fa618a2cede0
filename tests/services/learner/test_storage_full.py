"""A full disk at the service edge: a clear status naming the file, SQLite's first error kept,
one log line (no traceback) when telemetry cannot be finished at shutdown.

The registry's disk is made full with SQLite's ``PRAGMA max_page_count`` on the learner's own
connection (the database may not grow by a page: SQLite answers SQLITE_FULL, "database or disk
is full", on the real write path, and rolls the transaction back itself as on a real full
disk). The MCAP file's disk is made full at the OS level: its descriptor is pointed at
``/dev/full``, where every write fails with ENOSPC.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from pathlib import Path

import grpc
import pytest

from a2pr.v1 import learner_pb2, learner_pb2_grpc, telemetry_pb2
from services.learner.registry import RunRegistry, StorageError
from services.learner.server import LearnerServer, serve
from services.records import RunInfo, RunState, TrainingProgress, TrainingSpec
from services.telemetry.mcap_sink import McapSink
from services.telemetry.sinks import FanOutSink
from tests.security.hostile import InstantTrainer

SPEC = TrainingSpec(algorithm="td3bc", task="hopper-random", dataset="d.hdf5", steps=100)


def _fill(registry: RunRegistry) -> None:
    """No page left: the database may not grow, and rows are added until one does not fit."""
    with registry._lock:  # the registry's own connection: max_page_count is per connection
        pages = registry._conn.execute("PRAGMA page_count").fetchone()[0]
        registry._conn.execute(f"PRAGMA max_page_count = {pages}")
    for i in range(1000):
        try:
            registry.create_run(f"filler-{i}", SPEC, {"pad": "x" * 500}, {}, total_steps=100)
        except Exception:  # the disk is full now (today's error type or the fixed one)
            return
    raise AssertionError("the registry never filled up")


def _free(registry: RunRegistry) -> None:
    with registry._lock:
        registry._conn.execute("PRAGMA max_page_count = 1073741823")


def test_a_write_on_a_full_disk_raises_sqlites_first_error_not_the_rollbacks(tmp_path: Path) -> None:
    registry = RunRegistry(tmp_path / "registry.sqlite")
    _fill(registry)
    with pytest.raises(StorageError) as info:
        registry.create_run("one-more", SPEC, {"pad": "x" * 500}, {}, total_steps=100)
    assert info.value.full and info.value.path == tmp_path / "registry.sqlite"
    assert "database or disk is full" in str(info.value) and "rollback" not in str(info.value)
    # Nothing half-written, and the connection is usable again once there is room.
    assert registry.get("one-more") is None
    _free(registry)
    registry.create_run("one-more", SPEC, {}, {}, total_steps=100)
    assert registry.get("one-more") is not None
    registry.close()


@pytest.fixture
def server(tmp_path: Path, data_dir: Path) -> Iterator[LearnerServer]:
    server = serve(
        port=0, root_dir=tmp_path / "root", metrics_port=None, data_dir=data_dir, trainer_factory=InstantTrainer
    )
    try:
        yield server
    finally:
        server.stop()


def test_start_training_on_a_full_disk_is_resource_exhausted_naming_the_registry(
    server: LearnerServer, tmp_path: Path
) -> None:
    stub = learner_pb2_grpc.LearnerStub(grpc.insecure_channel(server.address))
    spec = telemetry_pb2.TrainingSpec(algorithm="td3bc", task="hopper-random", dataset="tiny-hopper.hdf5", steps=10)
    _fill(server.handler.registry)
    with pytest.raises(grpc.RpcError) as info:
        stub.StartTraining(learner_pb2.StartTrainingRequest(spec=spec), timeout=30)
    code, details = info.value.code(), info.value.details()
    assert code is grpc.StatusCode.RESOURCE_EXHAUSTED, (code, details)
    assert details.startswith("the disk is full: cannot write <root>/registry.sqlite"), details
    assert "database or disk is full" in details and str(tmp_path) not in details
    # Reads still answer; once there is room again a start works (no transaction left open).
    stub.ListRuns(learner_pb2.ListRunsRequest(), timeout=10)
    _free(server.handler.registry)
    run = stub.StartTraining(learner_pb2.StartTrainingRequest(spec=spec), timeout=30)
    assert run.run_id


def test_closing_telemetry_on_a_full_disk_logs_one_line_without_a_traceback(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    run = RunInfo(run_id="r1", state=RunState.RUNNING, spec=SPEC, total_steps=100)
    mcap = McapSink(tmp_path / "r1", run, flush_seconds=60.0)
    sink = FanOutSink([mcap])  # what the handler closes at shutdown
    for step in range(10):
        sink.on_metrics(TrainingProgress(step=step, total_steps=100, steps_per_second=1.0, metrics={"x_loss": 1.0}))
    full = os.open("/dev/full", os.O_WRONLY)
    try:
        os.dup2(full, mcap._file.fileno())  # from now on every write of the file fails with ENOSPC
    finally:
        os.close(full)
    with caplog.at_level(logging.INFO):
        for step in range(10, 5000):  # past the chunk size: the writer hits the disk
            sink.on_metrics(TrainingProgress(step=step, total_steps=100, steps_per_second=1.0, metrics={"x_loss": 1.0}))
        sink.close()
    records = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(records) == 1, [r.getMessage() for r in records]
    assert records[0].exc_info is None and "No space left on device" in records[0].getMessage()
    assert str(mcap.path) in records[0].getMessage()
