"""The telemetry sink protocol, the no-op sink and a fan-out that isolates failing sinks.

A sink is told about one run's training metrics, checkpoints and evaluation results. Sinks are
called on the training thread (metrics, checkpoints) and on RPC threads (evaluation results),
so each must be thread-safe and fast.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

from services.records import CheckpointInfo, EvalResult, TrainingProgress

log = logging.getLogger(__name__)


@runtime_checkable
class TelemetrySink(Protocol):
    """Where one run's telemetry goes."""

    def on_metrics(self, progress: TrainingProgress) -> None:
        """Training progress every log_every steps."""

    def on_checkpoint(self, info: CheckpointInfo) -> None:
        """A checkpoint file was written."""

    def on_eval(self, result: EvalResult) -> None:
        """An evaluation result was recorded (once per (step, kind, sigma))."""

    def on_skipped(self, steps: Sequence[int]) -> None:
        """An evaluator passed over these checkpoints."""

    def close(self) -> None:
        """The run ended (or the learner is shutting down): flush and release files."""


class NullSink:
    """Drops everything."""

    def on_metrics(self, progress: TrainingProgress) -> None:
        pass

    def on_checkpoint(self, info: CheckpointInfo) -> None:
        pass

    def on_eval(self, result: EvalResult) -> None:
        pass

    def on_skipped(self, steps: Sequence[int]) -> None:
        pass

    def close(self) -> None:
        pass


class FanOutSink:
    """Forwards to several sinks; a sink that raises is logged and does not affect the others
    (or the training thread that called it)."""

    def __init__(self, sinks: Sequence[TelemetrySink]) -> None:
        self.sinks = list(sinks)

    def _each(self, method: str, *args: object) -> None:
        for sink in self.sinks:
            try:
                getattr(sink, method)(*args)
            except Exception:
                log.exception("telemetry sink %s.%s failed", type(sink).__name__, method)

    def on_metrics(self, progress: TrainingProgress) -> None:
        self._each("on_metrics", progress)

    def on_checkpoint(self, info: CheckpointInfo) -> None:
        self._each("on_checkpoint", info)

    def on_eval(self, result: EvalResult) -> None:
        self._each("on_eval", result)

    def on_skipped(self, steps: Sequence[int]) -> None:
        self._each("on_skipped", steps)

    def close(self) -> None:
        self._each("close")
