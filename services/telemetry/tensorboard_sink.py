"""TensorBoard telemetry: one run's training and evaluation scalars as an event file.

The sink writes with torch's ``SummaryWriter`` (what the A2PR authors' code logs with), under
``log_dir/RUN_ID``, so ``tensorboard --logdir log_dir`` shows a2pr's runs beside a
researcher's own. Tags, by the step they belong to (training step or checkpoint step):

- ``train/steps_per_second`` and ``train/<name>`` for every training metric (the losses);
- ``eval/normalized_score``, ``eval/mean_return``, ``eval/std_return`` (the returns evaluation);
- ``value/q_estimate_mean``, ``value/mc_true_mean``, ``value/value_error_mean`` (critic vs
  Monte-Carlo true Q);
- ``noisy/sigma_<s>/normalized_score`` and ``noisy/sigma_<s>/mean_return`` per noise sigma.

Each scalar's wall time is the record's own (when it was measured), not the time it was
written. :func:`export_tensorboard` replays a run's MCAP segments through the same sink, which is
``a2pr runs export RUN --format tensorboard``. Needs the ``tensorboard`` extra.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from pathlib import Path

from a2pr_core.extras import require
from services.records import CheckpointInfo, EvalKind, EvalResult, TrainingProgress

EVENT_FILE_PATTERN = "events.out.tfevents.*"


def eval_scalars(result: EvalResult) -> dict[str, float]:
    """The TensorBoard tags and values of one evaluation result (fields that apply to its kind)."""
    if result.kind is EvalKind.RETURNS:
        prefix = "eval"
        fields = {
            "normalized_score": result.normalized_score,
            "mean_return": result.mean_return,
            "std_return": result.std_return,
        }
    elif result.kind is EvalKind.VALUE:
        prefix = "value"
        fields = {
            "q_estimate_mean": result.q_estimate_mean,
            "mc_true_mean": result.mc_true_mean,
            "value_error_mean": result.value_error_mean,
        }
    else:
        prefix = f"noisy/sigma_{result.noise_sigma:g}"
        fields = {"normalized_score": result.normalized_score, "mean_return": result.mean_return}
    return {f"{prefix}/{name}": float(value) for name, value in fields.items() if value is not None}


class TensorBoardSink:
    """Writes one run's scalars to ``log_dir/run_id/events.out.tfevents.*``."""

    def __init__(self, log_dir: Path, run_id: str, flush_seconds: float = 2.0) -> None:
        require("tensorboard", "the TensorBoard sink")
        from torch.utils.tensorboard import SummaryWriter

        self.path = Path(log_dir) / run_id
        self._writer = SummaryWriter(log_dir=str(self.path), flush_secs=max(1, round(flush_seconds)))
        self._lock = threading.Lock()
        self._closed = False
        self.scalars = 0  # written so far

    def _add(self, values: dict[str, float], step: int, at: float) -> None:
        with self._lock:
            if self._closed:
                return
            for tag, value in values.items():
                self._writer.add_scalar(tag, value, global_step=step, walltime=at or None)
            self.scalars += len(values)

    def on_metrics(self, progress: TrainingProgress) -> None:
        values = {"train/steps_per_second": float(progress.steps_per_second)}
        values.update({f"train/{name}": float(v) for name, v in progress.metrics.items()})
        self._add(values, progress.step, progress.time)

    def on_checkpoint(self, info: CheckpointInfo) -> None:
        pass  # a file, not a scalar: the MCAP file and the registry record it

    def on_eval(self, result: EvalResult) -> None:
        self._add(eval_scalars(result), result.step, result.finished_at)
        with self._lock:
            if not self._closed:
                self._writer.flush()  # a result is rare and wanted at once

    def on_skipped(self, steps: Sequence[int]) -> None:
        pass

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.close()


def export_tensorboard(run_dir: Path, log_dir: Path, topics: Sequence[str] | None = None) -> int:
    """Replay a run's MCAP segments into a fresh event file under ``log_dir/<run id>``.

    The run id is the run directory's name. Event files an earlier export left in that
    directory are removed first, so exporting twice does not show every point twice. Returns
    the number of scalars written.
    """
    from services import serde
    from services.telemetry.export import read_run
    from services.telemetry.mcap_sink import EVAL_TOPICS, TOPIC_METRICS

    run_dir = Path(run_dir)
    for old in (Path(log_dir) / run_dir.name).glob(EVENT_FILE_PATTERN):
        old.unlink()
    sink = TensorBoardSink(log_dir, run_dir.name)
    try:
        for m in read_run(run_dir, topics):
            if m.topic == TOPIC_METRICS:
                sink.on_metrics(serde.training_progress_from_proto(m.message))
            elif m.topic in EVAL_TOPICS.values():
                sink.on_eval(serde.eval_result_from_proto(m.message))
    finally:
        sink.close()
    return sink.scalars
