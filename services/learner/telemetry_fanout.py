"""Where a run's training reports go: the registry, its watchers and its telemetry sinks.

``RunCallbacks`` are the core Trainer's callbacks for one run (called on the training thread,
or from the run process's messages): each only writes the registry and the sinks and appends
to bounded queues, so a slow watcher never blocks training. ``TelemetryFanout`` keeps each
run's sinks (Prometheus series, MCAP segments, TensorBoard events) open after training ends,
so late evaluation results land, and closes idle ones so what a learner holds stays bounded.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from a2pr_core.evaluation import EvalReport
from a2pr_core.training import TrainingCallbacksBase
from services.learner.run_table import ActiveRun, RunTable
from services.records import CheckpointInfo, EvalResult, RunEvent, RunInfo, TrainingProgress, eval_result_from_report
from services.telemetry.mcap_sink import McapSink
from services.telemetry.prometheus_sink import LearnerMetrics, PrometheusSink
from services.telemetry.sinks import FanOutSink, NullSink, TelemetrySink

log = logging.getLogger(__name__)


class RunTelemetry:
    """One run's open sinks, kept open after training ends so late evaluation results land."""

    def __init__(self, sink: TelemetrySink, prometheus: PrometheusSink | None) -> None:
        self.sink = sink
        self.prometheus = prometheus
        self.last_used = time.monotonic()


class TelemetryFanout:
    """Each run's sinks, opened on first use and closed when idle (a janitor thread)."""

    def __init__(
        self,
        table: RunTable,
        metrics: LearnerMetrics | None,
        mcap: bool,
        tensorboard_dir: Path | None,
        linger_s: float,
        finished_keep: int,
    ) -> None:
        self.table = table
        self.metrics = metrics
        self.mcap = mcap
        self.tensorboard_dir = tensorboard_dir  # each run's scalars under tensorboard_dir/RUN_ID (None: not)
        self.linger_s = linger_s
        # Telemetry of ended runs (MCAP file and its flush thread, Prometheus series): that of the
        # newest finished_keep stays open until linger_s after its last use.
        self.finished_keep = finished_keep
        self._open: dict[str, RunTelemetry] = {}  # under table.lock
        self._janitor = threading.Thread(target=self._close_idle, name="a2pr-telemetry-janitor", daemon=True)
        self._janitor.start()

    def open(self, run: RunInfo) -> RunTelemetry:
        table = self.table
        with table.lock:
            existing = self._open.get(run.run_id)
            if existing is not None:
                existing.last_used = time.monotonic()
                return existing
            sinks: list[TelemetrySink] = []
            prometheus = None
            if self.metrics is not None:
                prometheus = self.metrics.sink(
                    run.run_id, run.spec.algorithm.lower(), run.train_config.get("task", run.spec.task)
                )
                sinks.append(prometheus)
            if self.mcap:
                try:
                    sinks.append(McapSink(table.run_dir(run.run_id), run))
                except OSError:
                    log.exception("run %s: cannot open its MCAP file; telemetry goes to Prometheus only", run.run_id)
            if self.tensorboard_dir is not None:
                from services.telemetry.tensorboard_sink import TensorBoardSink

                try:
                    sinks.append(TensorBoardSink(self.tensorboard_dir, run.run_id))
                except OSError as exc:  # a full or read-only disk: the run trains, its other sinks write
                    log.error("run %s: no TensorBoard events (%s)", run.run_id, exc)
            telemetry = RunTelemetry(FanOutSink(sinks) if sinks else NullSink(), prometheus)
            self._open[run.run_id] = telemetry
            return telemetry

    def for_run(self, run_id: str) -> RunTelemetry:
        """The run's sinks, reopened (a new MCAP segment) when the janitor had closed them."""
        with self.table.lock:
            telemetry = self._open.get(run_id)
            if telemetry is not None:
                telemetry.last_used = time.monotonic()
                return telemetry
        run = self.table.registry.get(run_id)
        assert run is not None
        return self.open(run)

    def touch(self, run_id: str) -> None:
        """The run's sinks were used now (its lingering starts over), if they are open."""
        with self.table.lock:
            telemetry = self._open.get(run_id)
            if telemetry is not None:
                telemetry.last_used = time.monotonic()

    def _close_idle(self) -> None:
        """Every 5 s: close the telemetry (MCAP segment, Prometheus series) of ended runs unused
        for ``linger_s``, and of settled ended runs older than the newest ``finished_keep``;
        forget the in-memory state of a closed, settled run. So the files, threads, series and
        memory one learner holds stay bounded however many runs it trains (a late result
        reopens a run's telemetry: a new segment)."""
        table = self.table
        while not table.closing.wait(5.0):
            now = time.monotonic()
            with table.lock:
                ended = sorted(
                    (
                        (a.ended_at, run_id)
                        for run_id, a in table.active.items()
                        if a.ended_at is not None and a.settled and run_id in self._open
                    ),
                    reverse=True,
                )
                excess = {run_id for _, run_id in ended[self.finished_keep :]}
                idle = [
                    run_id
                    for run_id, t in self._open.items()
                    if run_id in excess
                    or (
                        now - t.last_used > self.linger_s
                        and (run_id not in table.active or table.active[run_id].done.is_set())
                    )
                ]
                closing = [self._open.pop(run_id) for run_id in idle]
                for run_id in idle:
                    active = table.active.get(run_id)
                    if active is not None and active.settled:
                        del table.active[run_id]  # ended and settled: the registry has the rest
            for t in closing:
                t.sink.close()

    def close(self) -> None:
        """Close every run's sinks (after ``table.closing`` is set: the janitor ends too)."""
        with self.table.lock:
            telemetry = list(self._open.values())
            self._open.clear()
        for t in telemetry:
            t.sink.close()
        self._janitor.join(timeout=1.0)


class RunCallbacks(TrainingCallbacksBase):
    """The core Trainer's callbacks for one run; they run on the training thread (or the thread
    relaying the run process's messages) and only append to queues, write the registry and the
    telemetry sinks. ``record_results`` records the in-process evaluations (``EvaluationRecords``)."""

    def __init__(
        self,
        table: RunTable,
        telemetry: TelemetryFanout,
        record_results: Callable[[str, Sequence[EvalResult]], object],
        active: ActiveRun,
        total_steps: int,
    ) -> None:
        self.table = table
        self.telemetry = telemetry
        self.record_results = record_results
        self.active = active
        self.total_steps = total_steps

    def on_metrics(self, step: int, metrics: dict[str, float]) -> None:
        active = self.active
        now = time.monotonic()
        elapsed = now - active.last_time
        clean = {str(k): float(v) for k, v in metrics.items() if isinstance(v, (int, float))}
        measured = clean.pop("steps_per_second", None)  # the trainer's own figure, when it gives one
        if measured is not None:
            rate = measured
        else:
            rate = (step - active.last_step) / elapsed if elapsed > 0 and step > active.last_step else 0.0
        active.last_step, active.last_time = step, now
        progress = TrainingProgress(step=step, total_steps=self.total_steps, steps_per_second=rate, metrics=clean)
        self.table.registry.update_progress(active.run_id, step, rate, clean)  # its step: the furthest reached
        if step > active.reported_step:  # not a step a resumed run trains again
            active.reported_step = step
            active.events.publish(RunEvent(progress=progress))
        self.telemetry.for_run(active.run_id).sink.on_metrics(progress)

    def on_checkpoint(self, step: int, path: Path) -> None:
        active, path = self.active, Path(path)
        try:
            st = path.stat()
            info = CheckpointInfo(step=step, size_bytes=st.st_size, written_at=st.st_mtime, file_name=path.name)
        except OSError:
            info = CheckpointInfo(step=step, size_bytes=0, written_at=time.time(), file_name=path.name)
        # Durable records first (registry, MCAP flush), then tell streams and watchers.
        self.table.registry.update_checkpoint(active.run_id, step)
        self.telemetry.for_run(active.run_id).sink.on_checkpoint(info)
        active.checkpoints.notify()
        active.events.publish(RunEvent(checkpoint=info))

    def on_eval(self, step: int, report: EvalReport) -> None:
        result = eval_result_from_report(report, evaluator="learner")
        self.record_results(self.active.run_id, [result])
