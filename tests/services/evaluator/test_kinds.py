"""One enum of evaluation kinds: the core's EvalKind names the API's EVAL_KIND_*, the
evaluator's work items and the ``kind`` label of the evaluator's metrics."""

from __future__ import annotations

from prometheus_client import CollectorRegistry

from a2pr.v1 import telemetry_pb2
from a2pr_core.evaluation import EvalKind
from services import records, serde
from services.evaluator import actors
from services.evaluator.metrics import EvaluatorMetrics, sigma_label


def test_kinds_are_the_apis_names() -> None:
    assert records.EvalKind is EvalKind
    names = telemetry_pb2.EvalKind.keys()
    api = {name for name in names if name != "EVAL_KIND_UNSPECIFIED"}
    assert api == {f"EVAL_KIND_{k.value.upper()}" for k in EvalKind}
    for k in EvalKind:
        assert telemetry_pb2.EvalKind.Name(serde.eval_kind_to_proto(k)) == f"EVAL_KIND_{k.value.upper()}"
    assert set(actors.KINDS) == {k.value for k in EvalKind}


def test_the_evaluators_kind_label_values_are_the_kinds() -> None:
    metrics = EvaluatorMetrics(CollectorRegistry())
    for kind in actors.KINDS:
        metrics.results.labels("r", "a2pr", "hopper-random", kind, sigma_label(kind, 0.5)).inc()
    labels = {s.labels["kind"] for family in metrics.registry.collect() for s in family.samples if "kind" in s.labels}
    assert labels == {k.value for k in EvalKind}
