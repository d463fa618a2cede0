"""The learner API against a real server on 127.0.0.1, training real (tiny) A2PR runs."""

from __future__ import annotations

import json
import threading
import time
import urllib.request
from pathlib import Path

import grpc
import pytest
import torch
from google.protobuf import descriptor_pool
from google.protobuf.message_factory import GetMessageClass
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

from services.learner.client import LearnerClient
from services.learner.server import serve
from services.records import EvalKind, EvalResult, RunState

FAST = {"batch_size": 32}


def _start(client: LearnerClient, steps: int = 100, **fields: object):
    fields.setdefault("checkpoint_every", 50)
    fields.setdefault("log_every", 25)
    return client.start("a2pr", "hopper-random", steps, dataset="tiny-hopper.hdf5", overrides=FAST, **fields)


def _wait_ended(client: LearnerClient, run_id: str, timeout: float = 120.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        run = client.get(run_id)
        if run.state.ended:
            return run
        time.sleep(0.2)
    raise AssertionError(f"run {run_id} did not end within {timeout} s")


def test_reflection_only_client_round_trip(learner) -> None:
    """A client that knows nothing but what server reflection tells it (as grpcurl would)."""
    channel = grpc.insecure_channel(learner.address)
    pool = descriptor_pool.DescriptorPool(ProtoReflectionDescriptorDatabase(channel))
    service = pool.FindServiceByName("a2pr.v1.Learner")
    assert {m.name for m in service.methods} == {
        "StartTraining",
        "StopTraining",
        "GetRun",
        "ListRuns",
        "WatchRun",
        "StreamCheckpoints",
        "ReportEvaluation",
        "ListEvaluations",
    }

    def call(method: str, **fields: object):
        m = service.methods_by_name[method]
        request_cls = GetMessageClass(m.input_type)
        response_cls = GetMessageClass(m.output_type)
        stub = channel.unary_unary(
            f"/a2pr.v1.Learner/{method}",
            request_serializer=lambda msg: msg.SerializeToString(),
            response_deserializer=response_cls.FromString,
        )
        return stub(request_cls(**fields), timeout=30)

    spec_cls = GetMessageClass(pool.FindMessageTypeByName("a2pr.v1.TrainingSpec"))
    spec = spec_cls(
        algorithm="a2pr", task="hopper-random", dataset="tiny-hopper.hdf5", steps=50, checkpoint_every=50, log_every=25
    )
    spec.overrides.update(FAST)
    run = call("StartTraining", spec=spec)
    assert run.run_id and run.total_steps == 50 and run.config.algo_config["w1"] == 1.5  # hopper-random preset
    assert call("GetRun", run_id=run.run_id).run_id == run.run_id
    assert [r.run_id for r in call("ListRuns").runs] == [run.run_id]
    with LearnerClient(learner.address) as client:
        assert _wait_ended(client, run.run_id).state is RunState.COMPLETED
    channel.close()


def test_train_watch_stream_report_and_metrics(learner) -> None:
    from a2pr_core.checkpoint import load_checkpoint

    client = LearnerClient(learner.address)
    run = _start(client, steps=100)
    # Two consumers that never read: training must not wait for them.
    from a2pr.v1 import learner_pb2, learner_pb2_grpc

    raw = learner_pb2_grpc.LearnerStub(grpc.insecure_channel(learner.address))
    stalled = [
        raw.WatchRun(learner_pb2.WatchRunRequest(run_id=run.run_id)),
        raw.StreamCheckpoints(learner_pb2.StreamCheckpointsRequest(run_id=run.run_id)),
    ]
    blobs = []
    consumer = threading.Thread(target=lambda: blobs.extend(client.stream_checkpoints(run.run_id)))
    consumer.start()
    events: list = []
    watcher = threading.Thread(target=lambda: events.extend(client.watch(run.run_id, timeout=120)))
    watcher.start()
    consumer.join(60)
    assert _wait_ended(client, run.run_id).state is RunState.COMPLETED
    # The consumers follow the run as evaluators do: its watcher waits for the final results.
    watcher.join(1.0)
    assert watcher.is_alive(), "WatchRun ended before the final checkpoint's results"

    assert [(b.step, b.final) for b in blobs] == [(50, False), (100, True)]
    ckpt = load_checkpoint(blobs[-1].data)
    assert ckpt.step == 100 and ckpt.algo == "a2pr" and len(blobs[-1].data) > 1024 * 1024  # really chunked
    later = list(client.stream_checkpoints(run.run_id, from_step=51))
    assert [b.step for b in later] == [100]
    latest = list(client.stream_checkpoints(run.run_id, latest_only=True))
    assert [(b.step, b.skipped_steps, b.final) for b in latest] == [(100, (50,), True)]
    for call in stalled:
        call.cancel()

    results = [
        EvalResult(step=100, kind=EvalKind.RETURNS, normalized_score=1.5, mean_return=30.0, episodes=2),
        EvalResult(
            step=100, kind=EvalKind.VALUE, q_estimate_mean=5.0, mc_true_mean=4.0, value_error_mean=1.0, episodes=3
        ),
        EvalResult(step=100, kind=EvalKind.NOISY, noise_sigma=0.5, normalized_score=0.5, episodes=2),
    ]
    assert client.report(run.run_id, results, skipped_steps=[50]) == (3, 0)
    watcher.join(30)
    assert not watcher.is_alive(), "WatchRun did not end after the final results"
    assert events[0].run is not None and events[-1].run is not None
    assert events[-1].run.state is RunState.COMPLETED and events[-1].run.step == 100
    assert [e.progress.step for e in events if e.progress] == [25, 50, 75, 100]
    assert [e.checkpoint.step for e in events if e.checkpoint] == [50, 100]
    assert all(e.progress.steps_per_second > 0 for e in events if e.progress)
    assert [(e.evaluation.step, e.evaluation.kind) for e in events if e.evaluation] == [(100, r.kind) for r in results]
    assert client.report(run.run_id, results[:1]) == (0, 1)  # idempotent
    got = client.get(run.run_id)
    assert {(r.kind, r.noise_sigma) for r in got.latest_evaluations} == {
        (EvalKind.RETURNS, 0.0),
        (EvalKind.VALUE, 0.0),
        (EvalKind.NOISY, 0.5),
    }
    history = [e.evaluation for e in client.watch(run.run_id, include_history=True) if e.evaluation]
    assert len(history) == 3
    listed, skipped = client.evaluations(run.run_id)
    assert [(r.step, r.kind, r.noise_sigma) for r in listed] == [(r.step, r.kind, r.noise_sigma) for r in history]
    assert skipped == [50] and [r.q_estimate_mean for r in listed if r.kind is EvalKind.VALUE] == [5.0]
    assert client.evaluations(run.run_id, page_size=2) == (listed, [50])  # two pages, the same results
    assert client.evaluations(run.run_id, from_step=51) == (listed, [])  # the skipped step 50 is before it

    from prometheus_client.parser import text_string_to_metric_families

    text = urllib.request.urlopen(learner.metrics_url, timeout=5).read().decode()
    scraped = {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }
    labels = (("algorithm", "a2pr"), ("run", run.run_id), ("task", "hopper-random"))
    noisy = tuple(sorted((*labels, ("sigma", "0.5"))))
    assert scraped[("a2pr_train_steps_total", labels)] == 100
    assert scraped[("a2pr_eval_normalized_score", labels)] == 1.5
    assert scraped[("a2pr_eval_value_error", labels)] == 1.0
    assert scraped[("a2pr_eval_noisy_normalized_score", noisy)] == 0.5
    assert scraped[("a2pr_eval_skipped_checkpoints_total", labels)] == 1
    assert scraped[("a2pr_eval_latency_seconds_count", labels)] == 3
    assert scraped[("a2pr_eval_episodes_total", labels)] == 4
    assert got.mcap_files and got.mcap_files[0].startswith(f"runs/{run.run_id}/")
    client.close()

    # The MCAP file, finalized when the server stops, holds the run's telemetry.
    from services.telemetry.export import read_run

    learner.stop()
    topics = [m.topic for m in read_run(learner.handler.run_dir(run.run_id))]
    assert topics.count("/train/metrics") == 4 and topics.count("/checkpoints") == 2
    assert topics.count("/eval/returns") == topics.count("/eval/value") == topics.count("/eval/noisy") == 1


INVALID_SPECS = [
    ({"algorithm": "sac"}, "spec.algorithm"),
    ({"task": "pong-medium"}, "spec.task"),
    ({"task": ""}, "spec.task"),
    ({"steps": 0}, "spec.steps"),
    ({"steps": -5}, "spec.steps"),
    ({"steps": 10**12}, "spec.steps"),
    ({"seed": -1}, "spec.seed"),
    ({"checkpoint_every": 0}, "spec.checkpoint_every"),
    ({"eval_every": -1}, "spec.eval_every"),
    ({"log_every": 0}, "spec.log_every"),
    ({"eval_episodes": -1}, "spec.eval_episodes"),
    ({"mc_states": -2}, "spec.mc_states"),
    ({"noise_sigmas": [0.1, float("nan")]}, "spec.noise_sigmas[1]"),
    ({"noise_sigmas": [-1.0]}, "spec.noise_sigmas[0]"),
    ({"noise_sigmas": [float("inf")]}, "spec.noise_sigmas[0]"),
    ({"overrides": {"w2": -1.0}}, "spec.overrides.w2"),
    ({"overrides": {"no_such_knob": 1.0}}, "spec.overrides.no_such_knob"),
    ({"overrides": {"variant": "nope"}}, "spec.overrides.variant"),
    ({"overrides": {"batch_size": "big"}}, "spec.overrides.batch_size"),
    ({"dataset": "../etc/passwd"}, "spec.dataset"),
    ({"dataset": "/etc/passwd"}, "spec.dataset"),
    ({"dataset": "sub/dir.hdf5"}, "spec.dataset"),
    ({"dataset": "x" * 5000}, "spec.dataset"),
]


def test_watch_sends_every_result_of_a_report_while_an_evaluators_stream_closes(learner, monkeypatch) -> None:
    """An evaluator's checkpoint stream that closes while a ReportEvaluation call records its
    results (as the cancelled stalled stream above may) must not end WatchRun after the
    report's first result: the watcher gets every result of the call, then the run's record."""
    client = LearnerClient(learner.address)
    run = _start(client, steps=50)
    assert [b.step for b in client.stream_checkpoints(run.run_id)] == [50]  # follows to the final checkpoint
    assert _wait_ended(client, run.run_id).state is RunState.COMPLETED
    events: list = []
    watcher = threading.Thread(target=lambda: events.extend(client.watch(run.run_id, timeout=120)))
    watcher.start()
    deadline = time.monotonic() + 30
    while not events and time.monotonic() < deadline:  # subscribed: it sent the run's record
        time.sleep(0.05)
    assert events and watcher.is_alive()

    handler = learner.handler
    active = handler.table.active[run.run_id]
    add_evaluation = handler.registry.add_evaluation

    def add_then_a_stream_closes(run_id: str, result: EvalResult) -> bool:
        new = add_evaluation(run_id, result)
        closing = threading.Thread(target=handler.table.settle, args=(active,))  # what a closing stream runs
        closing.start()
        closing.join()
        return new

    monkeypatch.setattr(handler.registry, "add_evaluation", add_then_a_stream_closes)
    results = [
        EvalResult(step=50, kind=EvalKind.RETURNS, normalized_score=1.5, mean_return=30.0, episodes=2),
        EvalResult(step=50, kind=EvalKind.VALUE, q_estimate_mean=5.0, mc_true_mean=4.0, value_error_mean=1.0),
        EvalResult(step=50, kind=EvalKind.NOISY, noise_sigma=0.5, normalized_score=0.5, episodes=2),
    ]
    assert client.report(run.run_id, results) == (3, 0)
    watcher.join(30)
    assert not watcher.is_alive(), "WatchRun did not end after the final results"
    assert [e.evaluation.kind for e in events if e.evaluation] == [r.kind for r in results]
    assert events[-1].run is not None and len(events[-1].run.latest_evaluations) == 3


def test_each_invalid_request_gets_its_status_code_and_the_server_stays_up(learner) -> None:
    from a2pr.v1 import learner_pb2, learner_pb2_grpc, telemetry_pb2
    from services import serde
    from services.records import TrainingSpec

    channel = grpc.insecure_channel(learner.address)
    stub = learner_pb2_grpc.LearnerStub(channel)

    def expect(code: grpc.StatusCode, field: str, method, request) -> None:
        with pytest.raises(grpc.RpcError) as info:
            result = method(request, timeout=10)
            if not hasattr(result, "run_id") and not hasattr(result, "runs") and not hasattr(result, "recorded"):
                list(result)  # a stream: the error comes on the first read
        assert info.value.code() == code, (request, info.value.details())
        assert info.value.details().startswith(field), info.value.details()

    base = {"algorithm": "a2pr", "task": "hopper-random", "dataset": "tiny-hopper.hdf5", "steps": 10}
    for change, field in INVALID_SPECS:
        fields = {**base, **change}
        spec = serde.training_spec_to_proto(
            TrainingSpec(**{**fields, "noise_sigmas": tuple(fields.get("noise_sigmas", ()))})
        )
        expect(grpc.StatusCode.INVALID_ARGUMENT, field, stub.StartTraining, learner_pb2.StartTrainingRequest(spec=spec))
    expect(grpc.StatusCode.INVALID_ARGUMENT, "spec", stub.StartTraining, learner_pb2.StartTrainingRequest())
    expect(
        grpc.StatusCode.NOT_FOUND,
        "spec.dataset",
        stub.StartTraining,
        learner_pb2.StartTrainingRequest(spec=telemetry_pb2.TrainingSpec(**{**base, "dataset": "missing.hdf5"})),
    )
    expect(
        grpc.StatusCode.NOT_FOUND,
        "spec.dataset",
        stub.StartTraining,
        learner_pb2.StartTrainingRequest(
            spec=telemetry_pb2.TrainingSpec(**{**base, "dataset": "no-such-factory-name"})
        ),
    )
    for method, request_cls in (
        (stub.GetRun, learner_pb2.GetRunRequest),
        (stub.StopTraining, learner_pb2.StopTrainingRequest),
        (stub.WatchRun, learner_pb2.WatchRunRequest),
        (stub.StreamCheckpoints, learner_pb2.StreamCheckpointsRequest),
    ):
        expect(grpc.StatusCode.NOT_FOUND, "run_id", method, request_cls(run_id="no-such-run"))
        expect(grpc.StatusCode.INVALID_ARGUMENT, "run_id", method, request_cls(run_id="../x"))
        expect(grpc.StatusCode.INVALID_ARGUMENT, "run_id", method, request_cls(run_id=""))
    expect(grpc.StatusCode.INVALID_ARGUMENT, "states[0]", stub.ListRuns, learner_pb2.ListRunsRequest(states=[77]))
    expect(grpc.StatusCode.INVALID_ARGUMENT, "page_size", stub.ListRuns, learner_pb2.ListRunsRequest(page_size=-1))
    expect(grpc.StatusCode.INVALID_ARGUMENT, "page_token", stub.ListRuns, learner_pb2.ListRunsRequest(page_token="abc"))
    expect(
        grpc.StatusCode.NOT_FOUND, "run_id", stub.ReportEvaluation, learner_pb2.ReportEvaluationRequest(run_id="nope")
    )

    # A real run to report against (stopped right away: only the records matter here).
    run = stub.StartTraining(learner_pb2.StartTrainingRequest(spec=telemetry_pb2.TrainingSpec(**base)), timeout=30)
    good = telemetry_pb2.EvalResult(step=5, kind=telemetry_pb2.EVAL_KIND_RETURNS, normalized_score=1.0)
    bad_results = [
        (telemetry_pb2.EvalResult(step=5, kind=0), "results[0].kind"),
        (telemetry_pb2.EvalResult(step=5, kind=9), "results[0].kind"),
        (telemetry_pb2.EvalResult(step=-1, kind=1), "results[0].step"),
        (telemetry_pb2.EvalResult(step=10**9, kind=1), "results[0].step"),
        (telemetry_pb2.EvalResult(step=5, kind=3, noise_sigma=float("nan")), "results[0].noise_sigma"),
        (telemetry_pb2.EvalResult(step=5, kind=3, noise_sigma=-0.5), "results[0].noise_sigma"),
        (telemetry_pb2.EvalResult(step=5, kind=1, episodes=-3), "results[0].episodes"),
    ]
    for result, field in bad_results:
        expect(
            grpc.StatusCode.INVALID_ARGUMENT,
            field,
            stub.ReportEvaluation,
            learner_pb2.ReportEvaluationRequest(run_id=run.run_id, results=[result]),
        )
    expect(
        grpc.StatusCode.INVALID_ARGUMENT,
        "skipped_steps[1]",
        stub.ReportEvaluation,
        learner_pb2.ReportEvaluationRequest(run_id=run.run_id, skipped_steps=[1, -1]),
    )
    expect(
        grpc.StatusCode.INVALID_ARGUMENT,
        "from_step",
        stub.StreamCheckpoints,
        learner_pb2.StreamCheckpointsRequest(run_id=run.run_id, from_step=-1),
    )
    # Too many active runs (the fixture allows 2).
    runs = [
        stub.StartTraining(
            learner_pb2.StartTrainingRequest(spec=telemetry_pb2.TrainingSpec(**{**base, "steps": 10**6})), timeout=30
        )
    ]
    expect(
        grpc.StatusCode.RESOURCE_EXHAUSTED,
        "spec",
        stub.StartTraining,
        learner_pb2.StartTrainingRequest(spec=telemetry_pb2.TrainingSpec(**{**base, "steps": 10**6})),
    )
    for r in [run, *runs]:
        stub.StopTraining(learner_pb2.StopTrainingRequest(run_id=r.run_id), timeout=10)

    # Still up, still healthy, still recording (a result for the run's newest checkpoint).
    list(stub.WatchRun(learner_pb2.WatchRunRequest(run_id=run.run_id), timeout=60))
    good.step = stub.GetRun(learner_pb2.GetRunRequest(run_id=run.run_id), timeout=10).last_checkpoint_step
    ok = stub.ReportEvaluation(learner_pb2.ReportEvaluationRequest(run_id=run.run_id, results=[good]), timeout=10)
    assert ok.recorded == 1
    health = health_pb2_grpc.HealthStub(channel)
    for service in ("", "a2pr.v1.Learner"):
        status = health.Check(health_pb2.HealthCheckRequest(service=service), timeout=5).status
        assert status == health_pb2.HealthCheckResponse.SERVING
    channel.close()


def test_runs_survive_a_restart_and_interrupted_runs_resume(tmp_path: Path, data_dir: Path) -> None:
    root = tmp_path / "root"
    first = serve(port=0, root_dir=root, metrics_port=None, data_dir=data_dir, matmul_precision="medium")
    try:
        client = LearnerClient(first.address)
        done = _start(client, steps=50)
        _wait_ended(client, done.run_id)
        long = _start(client, steps=150)
        for event in client.watch(long.run_id):
            if event.checkpoint is not None:
                break  # the first checkpoint (step 50) is on disk
        client.close()
    finally:
        first.stop()  # the running run becomes INTERRUPTED

    stopped = serve(port=0, root_dir=root, metrics_port=None, data_dir=data_dir, resume=False)
    try:
        with LearnerClient(stopped.address) as client:
            states = {r.run_id: (r.state, r.last_checkpoint_step) for r in client.list()}
    finally:
        stopped.stop()
    assert states[done.run_id] == (RunState.COMPLETED, 50)
    assert states[long.run_id][0] is RunState.INTERRUPTED and states[long.run_id][1] >= 50

    resumed = serve(port=0, root_dir=root, metrics_port=None, data_dir=data_dir)
    try:
        with LearnerClient(resumed.address) as client:
            final = _wait_ended(client, long.run_id)
            assert final.state is RunState.COMPLETED and final.step == 150
            steps = [b.step for b in client.stream_checkpoints(long.run_id)]
    finally:
        resumed.stop()
    assert steps[-1] == 150 and 50 in steps
    # Every run of a learner trains with its precision (process-wide in torch): the resumed run
    # switched to the second learner's default instead of switching the process back to its own.
    assert (
        json.loads((root / "runs" / done.run_id / "config.json").read_text())["train"]["matmul_precision"] == "medium"
    )
    assert (
        json.loads((root / "runs" / long.run_id / "config.json").read_text())["train"]["matmul_precision"] == "highest"
    )
    assert torch.get_float32_matmul_precision() == "highest"
