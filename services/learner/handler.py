"""The learner's logic, free of gRPC: validation, run management, streams, evaluation records.

``LearnerHandler`` takes and returns ``services.records`` objects and raises the domain
exceptions below (each naming the offending field); ``servicer.py`` maps them to gRPC status
codes. It is the facade the servicer and the Connect port call; the work is done by its parts,
one job each, sharing the ``RunTable`` (the registry and the active runs, under one lock):

    specs.py             SpecChecker: a spec checked and resolved (TrainConfig, algorithm config, dataset)
    lifecycle.py         RunLifecycle: start, resume, train (thread or process), stop, end
    train_job.py         train_job: train one run, the same in a run thread and a run process
    telemetry_fanout.py  RunCallbacks, TelemetryFanout: training reports to registry, watchers, sinks
    run_streams.py       RunStreams: WatchRun and StreamCheckpoints
    evaluations.py       EvaluationRecords: reported results checked, recorded, shown

Each run trains in its own thread (or process); callbacks from training only append to
bounded queues, write the registry and the telemetry sinks, so a slow watcher or checkpoint
consumer never blocks training.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from a2pr_core.data.paths import default_data_dir
from a2pr_core.precision import check_matmul_precision
from services.learner.errors import InvalidArgument, LearnerError, NotFound, ResourceExhausted, page_bounds
from services.learner.evaluations import EvaluationRecords
from services.learner.lifecycle import RunLifecycle
from services.learner.ray_runs import RayPlacement
from services.learner.registry import RunRegistry
from services.learner.run_streams import OnEnd, RunStreams
from services.learner.run_table import RunTable
from services.learner.specs import MAX_STEPS, ResolvedSpec, SpecChecker
from services.learner.streams import CHUNK_SIZE, FINAL_RESULTS_WAIT_S
from services.learner.telemetry_fanout import TelemetryFanout
from services.records import CheckpointChunk, EvalResult, RunEvent, RunInfo, RunState, TrainingSpec
from services.telemetry.prometheus_sink import LearnerMetrics

__all__ = [
    "MAX_STEPS",
    "InvalidArgument",
    "LearnerError",
    "LearnerHandler",
    "NotFound",
    "OnEnd",
    "ResolvedSpec",
    "ResourceExhausted",
]


class LearnerHandler:
    """Runs, their training threads, their streams and their evaluation records.

    ``root_dir`` holds ``registry.sqlite`` and ``runs/<run_id>/`` (the trainer's output:
    ``checkpoints/step_XXXXXXXX.a2pr``; and ``telemetry-NNN.mcap``). Datasets are read from
    ``data_dir`` (made there when a factory name is missing and ``make_missing_datasets``).
    ``trainer_factory`` builds the trainer (default ``a2pr_core.training.Trainer``; same
    signature), so tests and benchmarks can substitute one.
    """

    def __init__(
        self,
        root_dir: Path,
        data_dir: Path | None = None,
        metrics: LearnerMetrics | None = None,
        max_active_runs: int = 4,
        max_steps: int = MAX_STEPS,
        watcher_queue: int = 256,
        chunk_size: int = CHUNK_SIZE,
        mcap: bool = True,
        make_missing_datasets: bool = True,
        telemetry_linger_s: float = 600.0,
        poll_s: float = 0.5,
        final_results_wait_s: float = FINAL_RESULTS_WAIT_S,
        finished_telemetry_keep: int = 20,
        trainer_factory: Callable[..., Any] | None = None,
        max_streams: int = 24,
        device: str = "cpu",
        run_processes: bool = False,
        matmul_precision: str = "highest",
        tensorboard_dir: Path | None = None,
        ray_placement: RayPlacement | None = None,
    ) -> None:
        if not (math.isfinite(final_results_wait_s) and final_results_wait_s >= 0):
            raise ValueError(f"final_results_wait_s: expected a finite number >= 0, got {final_results_wait_s!r}")
        self.root_dir = Path(root_dir).resolve()
        self.data_dir = Path(data_dir).resolve() if data_dir is not None else default_data_dir().resolve()
        self.metrics = metrics
        (self.root_dir / "runs").mkdir(parents=True, exist_ok=True)
        self.registry = RunRegistry(self.root_dir / "registry.sqlite")
        self.table = RunTable(self.root_dir, self.data_dir, self.registry, poll_s, final_results_wait_s)
        # Every run trains on the learner's device (cpu, cuda, cuda:N) and with its float32 matmul
        # precision (process-wide in torch, so not a per-run choice).
        self.specs = SpecChecker(
            self.data_dir, max_steps, device, check_matmul_precision(matmul_precision), make_missing_datasets
        )
        self.telemetry = TelemetryFanout(
            self.table,
            metrics,
            mcap,
            Path(tensorboard_dir).resolve() if tensorboard_dir is not None else None,
            telemetry_linger_s,
            finished_telemetry_keep,
        )
        self.eval_records = EvaluationRecords(self.table, self.telemetry, max_steps)
        self.streams = RunStreams(self.table, metrics, max_streams, chunk_size, max_steps)
        # Each run in its own process (services/learner/run_process.py), or in a Ray actor on a
        # cluster (services/learner/ray_runs.py); a trainer_factory (tests' stand-ins, not
        # picklable) trains in a thread of this process as before.
        self.lifecycle = RunLifecycle(
            self.table,
            self.specs,
            self.telemetry,
            self.eval_records,
            metrics,
            max_active_runs,
            watcher_queue,
            trainer_factory,
            run_processes and trainer_factory is None,
            ray_placement if trainer_factory is None else None,
        )

    # ------------------------------------------------------------------ settings and paths

    @property
    def poll_s(self) -> float:
        """How often a waiting stream looks again (its caller going away wakes it at once)."""
        return self.table.poll_s

    @poll_s.setter
    def poll_s(self, value: float) -> None:
        self.table.poll_s = value

    @property
    def max_streams(self) -> int:
        return self.streams.max_streams

    def run_dir(self, run_id: str) -> Path:
        return self.table.run_dir(run_id)

    def client_text(self, text: str) -> str:
        """``text`` without the server's paths (see ``RunTable.client_text``)."""
        return self.table.client_text(text)

    # ------------------------------------------------------------------------------ runs

    def validate_spec(self, spec: TrainingSpec) -> ResolvedSpec:
        """Check every field of ``spec``; raise InvalidArgument/NotFound naming it."""
        return self.specs.validate(spec)

    def start_training(self, spec: TrainingSpec) -> RunInfo:
        return self.lifecycle.start_training(spec)

    def resume_interrupted(self) -> list[str]:
        """Restart INTERRUPTED runs from their newest checkpoints, as many as there is room for."""
        return self.lifecycle.resume_interrupted()

    def stop_training(self, run_id: str) -> RunInfo:
        """Ask a run to stop: it is STOPPING until its final checkpoint is written, then STOPPED."""
        return self.lifecycle.stop_training(run_id)

    def get_run(self, run_id: str) -> RunInfo:
        return self.table.get_run(run_id)

    def list_runs(
        self, states: Sequence[RunState] = (), page_size: int = 0, page_token: str = ""
    ) -> tuple[list[RunInfo], str]:
        limit, offset = page_bounds(page_size, page_token, "ListRuns")
        runs, more = self.registry.list(states, limit=limit, offset=offset)
        return [self.table.with_files(r) for r in runs], (str(offset + limit) if more else "")

    # ----------------------------------------------------------------------------- streams

    def watch_run(
        self,
        run_id: str,
        include_history: bool = False,
        is_active: Callable[[], bool] = lambda: True,
        on_end: OnEnd = None,
    ) -> Iterator[RunEvent]:
        """The run's snapshot, optionally its recorded results, then its live events until it ends."""
        return self.streams.watch_run(run_id, include_history, is_active, on_end)

    def stream_checkpoints(
        self,
        run_id: str,
        from_step: int = 0,
        existing_only: bool = False,
        latest_only: bool = False,
        is_active: Callable[[], bool] = lambda: True,
        on_end: OnEnd = None,
    ) -> Iterator[CheckpointChunk]:
        """The run's checkpoint files with step >= from_step as chunks (see learner.proto)."""
        return self.streams.stream_checkpoints(run_id, from_step, existing_only, latest_only, is_active, on_end)

    # -------------------------------------------------------------------------- evaluation

    def report_evaluation(
        self, run_id: str, results: Sequence[EvalResult], skipped_steps: Sequence[int] = ()
    ) -> tuple[int, int]:
        """Record results and skipped checkpoints; returns (newly recorded, duplicates)."""
        return self.eval_records.report(run_id, results, skipped_steps)

    def evaluations(self, run_id: str) -> list[EvalResult]:
        return self.eval_records.evaluations(run_id)

    def list_evaluations(
        self, run_id: str, from_step: int = 0, page_size: int = 0, page_token: str = ""
    ) -> tuple[list[EvalResult], list[int], str]:
        """A page of the run's recorded results, the skipped steps (first page) and the next token."""
        return self.eval_records.page(run_id, from_step, page_size, page_token)

    # ---------------------------------------------------------------------------- shutdown

    def close(self, timeout: float = 30.0) -> None:
        """Stop every training thread (their runs become INTERRUPTED, to resume on restart),
        end the streams, close telemetry files and the registry."""
        actives = self.lifecycle.stop_all(timeout)
        if actives:
            # The runs have ended: give open streams one more poll to send the final Run event
            # and the checkpoint written at shutdown, then end every stream.
            time.sleep(min(2 * self.table.poll_s, 1.0))
        self.table.closing.set()
        for active in actives:
            self.table.settle(active, force=True)
        self.telemetry.close()
        self.registry.close()
