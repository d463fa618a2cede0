"""Limits: message size, concurrent runs, open streams, deadlines, and a checkpoint stream that
is never read (the learner's memory must not grow with it)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import grpc
import pytest
from prometheus_client import generate_latest

from a2pr.v1 import learner_pb2, learner_pb2_grpc, telemetry_pb2
from services.learner.client import LearnerClient
from services.learner.server import MAX_MESSAGE_BYTES, serve
from services.records import RunState
from tests.reliability.procs import ALGO, DATASET, FAST, TASK
from tests.security.hostile import BlockingTrainer

CODE = grpc.StatusCode
SPEC = telemetry_pb2.TrainingSpec(algorithm="td3bc", task="hopper-random", dataset="tiny-hopper.hdf5", steps=50)


@pytest.fixture
def blocking_learner(tmp_path: Path, data_dir: Path) -> Iterator[object]:
    server = serve(
        port=0,
        root_dir=tmp_path / "root",
        metrics_port=None,
        data_dir=data_dir,
        max_active_runs=1,
        trainer_factory=BlockingTrainer,
    )
    try:
        yield server
    finally:
        server.stop()


def _stub(server) -> learner_pb2_grpc.LearnerStub:
    channel = grpc.insecure_channel(server.address, options=[("grpc.max_send_message_length", 64 << 20)])
    return learner_pb2_grpc.LearnerStub(channel)


def _gauge(server, name: str) -> float:
    for line in generate_latest(server.handler.metrics.registry).decode().splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    raise AssertionError(name)


def test_a_message_over_the_limit_is_refused_and_the_server_stays_up(blocking_learner) -> None:
    stub = _stub(blocking_learner)
    for request in (
        learner_pb2.GetRunRequest(run_id="x" * (MAX_MESSAGE_BYTES + 1)),
        learner_pb2.ReportEvaluationRequest(run_id="r", skipped_steps=[2**40] * 1_000_000),
    ):
        with pytest.raises(grpc.RpcError) as err:
            getattr(stub, "GetRun" if isinstance(request, learner_pb2.GetRunRequest) else "ReportEvaluation")(
                request, timeout=10
            )
        assert err.value.code() is CODE.RESOURCE_EXHAUSTED
    assert stub.ListRuns(learner_pb2.ListRunsRequest(), timeout=10).runs == []


def test_concurrent_runs_over_the_limit_are_resource_exhausted(blocking_learner, monkeypatch) -> None:
    """A run that reads STOPPED has given its slot back. Once, the slot was freed a moment after
    the state was published, and a client that started a run on seeing STOPPED was refused;
    here that moment is half a second long."""
    handler = blocking_learner.handler
    publish = handler.table.set_state

    def publish_then_linger(active, state, *rest):  # type: ignore[no-untyped-def]
        publish(active, state, *rest)
        if state is RunState.STOPPED:
            time.sleep(0.5)

    monkeypatch.setattr(handler.table, "set_state", publish_then_linger)
    stub = _stub(blocking_learner)
    first = stub.StartTraining(learner_pb2.StartTrainingRequest(spec=SPEC), timeout=30)
    with pytest.raises(grpc.RpcError) as err:
        stub.StartTraining(learner_pb2.StartTrainingRequest(spec=SPEC), timeout=30)
    assert err.value.code() is CODE.RESOURCE_EXHAUSTED and "limit is 1" in err.value.details()
    stub.StopTraining(learner_pb2.StopTrainingRequest(run_id=first.run_id), timeout=10)
    deadline = time.monotonic() + 20
    while stub.GetRun(learner_pb2.GetRunRequest(run_id=first.run_id), timeout=10).state not in (
        learner_pb2.RUN_STATE_STOPPED,
        learner_pb2.RUN_STATE_FAILED,
    ):
        assert time.monotonic() < deadline
        time.sleep(0.1)
    stub.StartTraining(learner_pb2.StartTrainingRequest(spec=SPEC), timeout=30)  # room again


def test_deadlines_end_streams_and_free_them_on_the_server(blocking_learner) -> None:
    stub = _stub(blocking_learner)
    run = stub.StartTraining(learner_pb2.StartTrainingRequest(spec=SPEC), timeout=30)
    for call in (
        lambda: stub.WatchRun(learner_pb2.WatchRunRequest(run_id=run.run_id), timeout=1.0),
        lambda: stub.StreamCheckpoints(learner_pb2.StreamCheckpointsRequest(run_id=run.run_id), timeout=1.0),
    ):
        started = time.monotonic()
        with pytest.raises(grpc.RpcError) as err:
            for _ in call():
                pass
        assert err.value.code() is CODE.DEADLINE_EXCEEDED and time.monotonic() - started < 5
    deadline = time.monotonic() + 10
    while _gauge(blocking_learner, "a2pr_learner_watchers") != 0:  # the server let go of both
        assert time.monotonic() < deadline, "a stream outlived its deadline on the server"
        time.sleep(0.2)


def test_a_cancelled_stream_frees_its_slot_at_once_not_at_its_next_poll(blocking_learner) -> None:
    """With a 60 s poll, only the cancellation callback can end the server's wait in time."""
    stub = _stub(blocking_learner)
    blocking_learner.handler.poll_s = 60.0
    run = stub.StartTraining(learner_pb2.StartTrainingRequest(spec=SPEC), timeout=30)
    for open_call in (
        lambda: stub.WatchRun(learner_pb2.WatchRunRequest(run_id=run.run_id), timeout=120),
        lambda: stub.StreamCheckpoints(learner_pb2.StreamCheckpointsRequest(run_id=run.run_id), timeout=120),
    ):
        call = open_call()
        deadline = time.monotonic() + 10
        while _gauge(blocking_learner, "a2pr_learner_watchers") != 1:  # the server is waiting in it
            assert time.monotonic() < deadline
            time.sleep(0.05)
        time.sleep(0.3)
        call.cancel()
        started = time.monotonic()
        while _gauge(blocking_learner, "a2pr_learner_watchers") != 0:
            assert time.monotonic() - started < 5, "a cancelled stream held its slot until its poll timed out"
            time.sleep(0.05)


def test_streams_past_the_limit_are_refused_and_unary_calls_still_get_through(blocking_learner) -> None:
    stub = _stub(blocking_learner)
    run = stub.StartTraining(learner_pb2.StartTrainingRequest(spec=SPEC), timeout=30)
    limit = blocking_learner.handler.max_streams
    open_calls, refused = [], 0
    try:
        for _ in range(limit + 5):
            call = stub.WatchRun(learner_pb2.WatchRunRequest(run_id=run.run_id), timeout=60)
            try:
                next(call)
                open_calls.append(call)
            except grpc.RpcError as exc:
                assert exc.code() is CODE.RESOURCE_EXHAUSTED
                refused += 1
        assert len(open_calls) == limit and refused == 5
        started = time.monotonic()
        stub.GetRun(learner_pb2.GetRunRequest(run_id=run.run_id), timeout=5)
        assert time.monotonic() - started < 5
    finally:
        for call in open_calls:
            call.cancel()


@pytest.mark.slow
def test_stalled_checkpoint_readers_do_not_grow_the_learners_memory(learner_proc, tmp_path: Path) -> None:
    """Four streams that never read while 20 checkpoints of 3.4 MB are written: were the learner
    to queue them, its RSS would grow by ~270 MB."""
    learner = learner_proc(tmp_path / "root", metrics=False)
    client = LearnerClient(learner.address)
    run = client.start(ALGO, TASK, 400, dataset=DATASET, overrides=FAST, checkpoint_every=20, log_every=20)
    events = client.watch(run.run_id)
    for event in events:
        if event.checkpoint is not None:
            break
    stub = learner_pb2_grpc.LearnerStub(grpc.insecure_channel(learner.address))
    stalled = [
        stub.StreamCheckpoints(learner_pb2.StreamCheckpointsRequest(run_id=run.run_id), timeout=600) for _ in range(4)
    ]  # opened, never read
    time.sleep(1.0)
    baseline = learner.rss_bytes()
    peak = baseline
    for _event in events:
        peak = max(peak, learner.rss_bytes())
    ckpt_bytes = sum(p.stat().st_size for p in (tmp_path / "root" / "runs" / run.run_id / "checkpoints").iterdir())
    assert ckpt_bytes > 60e6
    growth = peak - baseline
    print(
        f"learner RSS {baseline / 1e6:.0f} MB -> peak {peak / 1e6:.0f} MB with 4 stalled readers "
        f"over {ckpt_bytes / 1e6:.0f} MB of checkpoints"
    )
    assert growth < 40e6, growth
    for call in stalled:
        call.cancel()
    client.close()
