"""Control characters in free text: refused at the edge naming the field, never echoed raw.

A real server and the stubs protoc generates; a stub trainer that records one checkpoint, so a
report for it is otherwise valid and only its text can be refused.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import pytest
from google.protobuf import struct_pb2

from a2pr.v1 import learner_pb2, learner_pb2_grpc, telemetry_pb2
from services.learner.server import LearnerServer, serve
from services.security.text import escape_controls, quote
from tests.security.hostile import InstantTrainer

CONTROLS = ["\x00", "\x07", "\t", "\n", "\x1b", "\x7f", "\x85", "\u2028"]


class CheckpointingTrainer(InstantTrainer):
    """Reports one checkpoint at its last step (no file: the learner records the step)."""

    def __init__(self, cfg: Any, dataset: Any, out_dir: Path, callbacks: Any = (), evaluate: bool = False) -> None:
        super().__init__(cfg, dataset, out_dir, callbacks, evaluate)
        self.out_dir, self.callbacks = out_dir, list(callbacks)

    def run(self, stop_event: threading.Event | None = None) -> Any:
        for cb in self.callbacks:
            cb.on_checkpoint(self.cfg.steps, self.out_dir / "checkpoints" / "step_missing.a2pr")
        return super().run(stop_event)


@pytest.fixture(scope="module")
def learner(tmp_path_factory: pytest.TempPathFactory, data_dir: Path) -> Iterator[LearnerServer]:
    root = tmp_path_factory.mktemp("controls") / "root"
    server = serve(port=0, root_dir=root, metrics_port=None, data_dir=data_dir, trainer_factory=CheckpointingTrainer)
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="module")
def stub(learner: LearnerServer) -> learner_pb2_grpc.LearnerStub:
    return learner_pb2_grpc.LearnerStub(grpc.insecure_channel(learner.address))


def _spec(**fields: Any) -> telemetry_pb2.TrainingSpec:
    overrides = fields.pop("overrides", None)
    spec = telemetry_pb2.TrainingSpec(
        algorithm="td3bc", task="hopper-random", dataset="tiny-hopper.hdf5", steps=10, **fields
    )
    if overrides is not None:
        spec.overrides.CopyFrom(overrides)
    return spec


def _refused(call: Any, request: Any) -> str:
    with pytest.raises(grpc.RpcError) as info:
        call(request, timeout=30)
    assert info.value.code() is grpc.StatusCode.INVALID_ARGUMENT, (info.value.code(), info.value.details())
    details = info.value.details()
    assert escape_controls(details) == details, f"raw control characters in {details!r}"
    return details


@pytest.fixture(scope="module")
def run_id(stub: learner_pb2_grpc.LearnerStub) -> str:
    run = stub.StartTraining(learner_pb2.StartTrainingRequest(spec=_spec()), timeout=30)
    for _ in stub.WatchRun(learner_pb2.WatchRunRequest(run_id=run.run_id), timeout=30):
        pass  # ends when the run has ended
    assert stub.GetRun(learner_pb2.GetRunRequest(run_id=run.run_id), timeout=10).last_checkpoint_step == 10
    return run.run_id


def _result(**fields: Any) -> telemetry_pb2.EvalResult:
    extra = fields.pop("extra", {})
    r = telemetry_pb2.EvalResult(
        step=10, kind=telemetry_pb2.EVAL_KIND_RETURNS, mean_return=1.0, normalized_score=2.0, episodes=1, **fields
    )
    r.extra.update(extra)
    return r


@pytest.mark.parametrize("c", CONTROLS, ids=[f"U+{ord(c):04X}" for c in CONTROLS])
def test_a_report_with_a_control_character_is_refused_and_nothing_is_stored(
    stub: learner_pb2_grpc.LearnerStub, run_id: str, c: str
) -> None:
    report = stub.ReportEvaluation
    d = _refused(report, learner_pb2.ReportEvaluationRequest(run_id=run_id, results=[_result(evaluator=f"ev{c}il")]))
    assert d.startswith("results[0].evaluator: control character"), d
    d = _refused(
        report, learner_pb2.ReportEvaluationRequest(run_id=run_id, results=[_result(), _result(extra={f"a{c}b": 1.0})])
    )
    assert d.startswith("results[1].extra: control character"), d
    assert quote(f"a{c}b") in d
    listed = stub.ListEvaluations(learner_pb2.ListEvaluationsRequest(run_id=run_id), timeout=10)
    assert list(listed.results) == []  # neither report recorded anything (the second had a good result first)


@pytest.mark.parametrize("c", CONTROLS, ids=[f"U+{ord(c):04X}" for c in CONTROLS])
def test_a_spec_with_a_control_character_is_refused_naming_the_field(
    stub: learner_pb2_grpc.LearnerStub, run_id: str, c: str
) -> None:
    start = stub.StartTraining
    before = len(stub.ListRuns(learner_pb2.ListRunsRequest(), timeout=10).runs)
    key = struct_pb2.Struct()
    key.update({f"w{c}2": 0.4})
    d = _refused(start, learner_pb2.StartTrainingRequest(spec=_spec(overrides=key)))
    assert d.startswith("spec.overrides: control character") and quote(f"w{c}2") in d, d
    value = struct_pb2.Struct()
    value.update({"variant": f"paper{c}"})
    d = _refused(start, learner_pb2.StartTrainingRequest(spec=_spec(overrides=value)))
    assert d.startswith("spec.overrides.variant: control character"), d
    nested = struct_pb2.Struct()
    nested.update({"a": {"b": [1, f"x{c}"]}})
    assert _refused(start, learner_pb2.StartTrainingRequest(spec=_spec(overrides=nested))).startswith(
        "spec.overrides.a.b[1]: control character"
    )
    for name in ("algorithm", "task", "dataset"):
        spec = _spec()
        setattr(spec, name, f"{getattr(spec, name)}{c}")
        assert _refused(start, learner_pb2.StartTrainingRequest(spec=spec)).startswith(f"spec.{name}: control"), name
    assert len(stub.ListRuns(learner_pb2.ListRunsRequest(), timeout=10).runs) == before


def test_ids_and_tokens_with_control_characters_are_refused(stub: learner_pb2_grpc.LearnerStub, run_id: str) -> None:
    assert _refused(stub.GetRun, learner_pb2.GetRunRequest(run_id=f"{run_id}\x00")).startswith("run_id: control")
    assert _refused(stub.StopTraining, learner_pb2.StopTrainingRequest(run_id="\x1b[2J")).startswith("run_id:")
    d = _refused(stub.ListRuns, learner_pb2.ListRunsRequest(page_token="\x1b[31m1"))
    assert d.startswith("page_token: control"), d
    watch = stub.WatchRun(learner_pb2.WatchRunRequest(run_id="x\ny"), timeout=10)
    with pytest.raises(grpc.RpcError) as info:
        next(iter(watch))
    assert info.value.code() is grpc.StatusCode.INVALID_ARGUMENT and info.value.details().startswith("run_id:")
    # Not a control character, but a digit int() cannot read: a client error, not INTERNAL.
    d = _refused(stub.ListEvaluations, learner_pb2.ListEvaluationsRequest(run_id=run_id, page_token="\u00b2"))
    assert d.startswith("page_token:"), d


def test_an_unknown_override_key_is_echoed_escaped(stub: learner_pb2_grpc.LearnerStub) -> None:
    """A message from deeper validation (a key the algorithm does not have) escapes what it quotes."""
    overrides = struct_pb2.Struct()
    overrides.update({"no_such_knob\u200b": 1.0})  # a format character (not refused): still quoted
    d = _refused(stub.StartTraining, learner_pb2.StartTrainingRequest(spec=_spec(overrides=overrides)))
    assert d.startswith("spec.overrides"), d
