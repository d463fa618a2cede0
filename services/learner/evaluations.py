"""A run's evaluation results: checked, recorded once, shown to its watchers and sinks.

Results come from evaluators (ReportEvaluation) and from the learner's own in-process
evaluations (``RunCallbacks.on_eval``). Each is checked against the run (its step one the run
has checkpointed, every figure finite and of its kind), recorded idempotently by run, step,
kind and sigma, then published to the run's watchers and telemetry.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from a2pr_core.checkpoint import checkpoint_path
from services.learner.errors import InvalidArgument, check_int, page_bounds, short
from services.learner.run_table import RunTable
from services.learner.specs import MAX_STEPS
from services.learner.telemetry_fanout import TelemetryFanout
from services.records import RESULT_FIGURES, EvalKind, EvalResult, RunEvent
from services.telemetry.prometheus_sink import PrometheusSink

MAX_RESULTS_PER_REPORT = 1000
MAX_SKIPPED_PER_REPORT = 10_000
MAX_EXTRA = 64
MAX_NAME = 128

# The figures each kind of result carries (the others must be absent).
_KIND_FIELDS: dict[EvalKind, tuple[str, ...]] = {
    EvalKind.RETURNS: ("mean_return", "std_return", "normalized_score"),
    EvalKind.NOISY: ("mean_return", "std_return", "normalized_score"),
    EvalKind.VALUE: ("q_estimate_mean", "mc_true_mean", "value_error_mean"),
}


class EvaluationRecords:
    """Reports in, recorded results out (ReportEvaluation, ListEvaluations)."""

    def __init__(self, table: RunTable, telemetry: TelemetryFanout, max_steps: int) -> None:
        self.table = table
        self.telemetry = telemetry
        self.max_steps = max_steps

    def report(self, run_id: str, results: Sequence[EvalResult], skipped_steps: Sequence[int] = ()) -> tuple[int, int]:
        """Record results (idempotent by run, step, kind, sigma) and skipped checkpoints;
        returns (newly recorded, duplicates)."""
        run = self.table.get(run_id)
        if len(results) > MAX_RESULTS_PER_REPORT:
            raise InvalidArgument("results", f"at most {MAX_RESULTS_PER_REPORT} results per call, got {len(results)}")
        if len(skipped_steps) > MAX_SKIPPED_PER_REPORT:
            raise InvalidArgument(
                "skipped_steps", f"at most {MAX_SKIPPED_PER_REPORT} per call, got {len(skipped_steps)}"
            )
        last = run.last_checkpoint_step
        for i, r in enumerate(results):
            check_result(f"results[{i}]", r, last)
        for i, step in enumerate(skipped_steps):
            check_int(f"skipped_steps[{i}]", step, minimum=0, maximum=run.total_steps)
        for i, step in enumerate(skipped_steps):
            check_checkpoint_step(f"skipped_steps[{i}]", step, last)
        active = self.table.active_run(run_id)
        # At its end an ended run's watchers, which may have waited for these, settle.
        with self.table.counted(active, "reports_in_flight"):
            recorded, duplicates = self.record(run_id, results)
            if skipped_steps:
                new = self.table.registry.add_skipped(run_id, skipped_steps)
                if new:
                    self.telemetry.for_run(run_id).sink.on_skipped(list(skipped_steps)[:new])
        return recorded, duplicates

    def record(self, run_id: str, results: Sequence[EvalResult]) -> tuple[int, int]:
        """Record checked results; each new one goes to the run's watchers and sinks."""
        recorded = duplicates = 0
        active = self.table.active_run(run_id)
        for result in results:
            if not self.table.registry.add_evaluation(run_id, result):
                duplicates += 1
                continue
            recorded += 1
            if active is not None:
                active.events.publish(RunEvent(evaluation=result))
            telemetry = self.telemetry.for_run(run_id)
            if telemetry.prometheus is not None:
                self._note_checkpoint_time(run_id, result.step, telemetry.prometheus)
            telemetry.sink.on_eval(result)
        return recorded, duplicates

    def _note_checkpoint_time(self, run_id: str, step: int, sink: PrometheusSink) -> None:
        try:
            sink.checkpoint_written_at(
                step, checkpoint_path(self.table.run_dir(run_id) / "checkpoints", step).stat().st_mtime
            )
        except OSError:
            pass

    def evaluations(self, run_id: str) -> list[EvalResult]:
        self.table.get(run_id)
        return self.table.registry.evaluations(run_id)

    def page(
        self, run_id: str, from_step: int = 0, page_size: int = 0, page_token: str = ""
    ) -> tuple[list[EvalResult], list[int], str]:
        """A page of the run's recorded results with step >= from_step, the skipped steps (first
        page only) and the next page's token ("" on the last)."""
        self.table.get(run_id)
        check_int("from_step", from_step, minimum=0, maximum=self.max_steps)
        limit, offset = page_bounds(page_size, page_token, "ListEvaluations")
        results, more = self.table.registry.evaluations_page(run_id, from_step, limit=limit, offset=offset)
        skipped = self.table.registry.skipped(run_id, from_step) if offset == 0 else []
        return results, skipped, (str(offset + limit) if more else "")


def check_checkpoint_step(field: str, step: int, last_checkpoint_step: int) -> None:
    """A reported step must be one the run has checkpointed (evaluators evaluate checkpoints)."""
    if last_checkpoint_step < 0:
        raise InvalidArgument(field, f"the run has written no checkpoint yet, got step {step}")
    if step > last_checkpoint_step:
        raise InvalidArgument(field, f"step {step} is after the run's newest checkpoint (step {last_checkpoint_step})")


def _check_finite(field: str, value: float, minimum: float | None = None) -> None:
    if not math.isfinite(value) or (minimum is not None and value < minimum):
        bound = f" >= {minimum:g}" if minimum is not None else ""
        raise InvalidArgument(field, f"expected a finite number{bound}, got {value!r}")


def check_result(field: str, r: EvalResult, last_checkpoint_step: int) -> None:
    """One reported result: its step a checkpoint of the run, every figure finite and of its kind."""
    check_int(f"{field}.step", r.step, minimum=0, maximum=MAX_STEPS)
    check_int(f"{field}.episodes", r.episodes, minimum=0, maximum=10**9)
    _check_finite(f"{field}.noise_sigma", r.noise_sigma, minimum=0.0)
    kind_name = f"EVAL_KIND_{r.kind.name}"
    if r.kind is EvalKind.NOISY and not r.noise_sigma > 0:
        raise InvalidArgument(f"{field}.noise_sigma", f"an {kind_name} result needs a sigma > 0, got {r.noise_sigma!r}")
    if r.kind is not EvalKind.NOISY and r.noise_sigma != 0:
        raise InvalidArgument(
            f"{field}.noise_sigma", f"applies to EVAL_KIND_NOISY only; {kind_name} needs 0, got {r.noise_sigma!r}"
        )
    allowed = _KIND_FIELDS[r.kind]
    for name in RESULT_FIGURES:
        value = getattr(r, name)
        if value is None:
            continue
        if name not in allowed:
            raise InvalidArgument(f"{field}.{name}", f"not a figure of {kind_name} results (those are {list(allowed)})")
        _check_finite(f"{field}.{name}", value, minimum=0.0 if name == "std_return" else None)
    if len(r.extra) > MAX_EXTRA:
        raise InvalidArgument(f"{field}.extra", f"at most {MAX_EXTRA} figures, got {len(r.extra)}")
    for key, value in r.extra.items():
        if not key or len(key) > MAX_NAME:
            raise InvalidArgument(f"{field}.extra", f"expected names of 1..{MAX_NAME} characters, got {short(key)}")
        _check_finite(f"{field}.extra[{key!r}]", value)
    if len(r.evaluator) > 256:
        raise InvalidArgument(f"{field}.evaluator", f"at most 256 characters, got {len(r.evaluator)}")
    _check_finite(f"{field}.duration_seconds", r.duration_seconds, minimum=0.0)
    _check_finite(f"{field}.finished_at", r.finished_at, minimum=0.0)
    check_checkpoint_step(f"{field}.step", r.step, last_checkpoint_step)
