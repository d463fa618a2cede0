"""A run's life in the learner: start (or resume), train in a thread or a process, stop, end.

Each run gets a thread. It trains there (``train_job``) or, with ``run_processes``, starts the
run's process (``run_process.py``, which calls the same ``train_job``) and relays its
messages, or, with a Ray placement, starts the run's Ray actor (``ray_runs.py``, the same
``train_job`` again, started anew when its node is lost) and relays the messages it drains
from it. Either way the run's reports reach the registry, watchers and sinks through the
same ``RunCallbacks``, and its end is recorded the same way: COMPLETED, STOPPED, INTERRUPTED
(a shutdown: resumed on restart) or FAILED with the reason.
"""

from __future__ import annotations

import logging
import os
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from a2pr_core.config import AlgoConfig, TrainConfig, config_to_dict
from services.learner.errors import MAX_PAGE_SIZE, ResourceExhausted
from services.learner.evaluations import EvaluationRecords
from services.learner.ray_runs import RayPlacement, RayRun
from services.learner.registry import StorageError
from services.learner.run_process import RunFailed, RunProcess
from services.learner.run_table import ActiveRun, RunTable
from services.learner.specs import SpecChecker
from services.learner.telemetry_fanout import RunCallbacks, TelemetryFanout
from services.learner.train_job import TrainJob, train_job
from services.records import RunInfo, RunState, TrainingSpec
from services.telemetry.prometheus_sink import LearnerMetrics

log = logging.getLogger(__name__)


class RunLifecycle:
    """Starts, resumes, trains, stops and ends the learner's runs."""

    def __init__(
        self,
        table: RunTable,
        specs: SpecChecker,
        telemetry: TelemetryFanout,
        evaluations: EvaluationRecords,
        metrics: LearnerMetrics | None,
        max_active_runs: int,
        watcher_queue: int,
        trainer_factory: Callable[..., Any] | None,
        run_processes: bool,
        ray_placement: RayPlacement | None = None,
    ) -> None:
        self.table = table
        self.specs = specs
        self.telemetry = telemetry
        self.evaluations = evaluations
        self.metrics = metrics
        self.max_active_runs = max_active_runs
        self.watcher_queue = watcher_queue
        self.trainer_factory = trainer_factory
        self.run_processes = run_processes
        self.ray_placement = ray_placement  # runs train in Ray actors on its cluster (None: on this host)
        self.shutting_down = threading.Event()  # set first when the learner closes: refuses new runs

    def _job(
        self, run_id: str, cfg: TrainConfig, algo_config: AlgoConfig, dataset_source: str, evaluate: bool
    ) -> TrainJob:
        return TrainJob(
            train_config=cfg,
            algo_config=algo_config,
            dataset_source=dataset_source,
            data_dir=self.specs.data_dir,
            make_missing_datasets=self.specs.make_missing_datasets,
            run_dir=self.table.run_dir(run_id),
            evaluate=evaluate,
        )

    def _active_count(self) -> int:
        """Runs holding a slot of ``max_active_runs`` (under the table's lock)."""
        return sum(1 for a in self.table.active.values() if a.holds_slot)

    def start_training(self, spec: TrainingSpec) -> RunInfo:
        resolved = self.specs.validate(spec)
        table = self.table
        with table.lock:
            if self.shutting_down.is_set() or table.closing.is_set():
                raise ResourceExhausted("server", "the learner is shutting down")
            active_count = self._active_count()
            if active_count >= self.max_active_runs:
                raise ResourceExhausted(
                    "spec",
                    f"{active_count} runs are active, the learner's limit is {self.max_active_runs}; stop one or wait",
                )
            cfg = resolved.train_config
            run_id = f"{time.strftime('%Y%m%d-%H%M%S')}-{cfg.algo}-{cfg.task}-{uuid.uuid4().hex[:6]}"
            run = table.registry.create_run(
                run_id, spec, config_to_dict(cfg), config_to_dict(resolved.algo_config), total_steps=cfg.steps
            )
            job = self._job(run_id, cfg, resolved.algo_config, resolved.dataset_source, spec.evaluate_in_learner)
            self._launch(run, job)
        return table.get_run(run_id)

    def resume_interrupted(self) -> list[str]:
        """Restart INTERRUPTED runs from their newest checkpoints, oldest first, as many as
        ``max_active_runs`` leaves room for; returns their ids. The others stay INTERRUPTED
        (a later start with room resumes them)."""
        table = self.table
        runs, _ = table.registry.list(states=[RunState.INTERRUPTED], limit=MAX_PAGE_SIZE)
        resumed: list[str] = []
        for n, run in enumerate(reversed(runs)):  # the registry lists newest first
            with table.lock:
                room = self.max_active_runs - self._active_count()
            if room <= 0:
                left = [r.run_id for r in list(reversed(runs))[n:]]
                log.warning(
                    "not resuming %d interrupted run(s), the learner's limit (--max-runs %d) is reached: %s",
                    len(left),
                    self.max_active_runs,
                    ", ".join(left),
                )
                break
            try:
                values = dict(run.train_config)
                values["noise_sigmas"] = tuple(values.get("noise_sigmas", ()))
                trained_with = values.get("matmul_precision", "highest")
                # Process-wide in torch: a run resumes with this learner's precision, never its own
                # (which would switch every other run of the process too).
                values["matmul_precision"] = self.specs.matmul_precision
                cfg = TrainConfig(**values)
                algo_config = cfg.algo_config()
            except Exception as exc:  # a registry row from an incompatible version
                table.registry.set_state(run.run_id, RunState.FAILED, f"cannot resume: {exc}")
                continue
            with table.lock:
                resume_step = max(run.last_checkpoint_step, 0)  # where the trainer picks up
                job = self._job(run.run_id, cfg, algo_config, cfg.dataset, run.spec.evaluate_in_learner)
                self._launch(run, job, resume_step=resume_step)
            resumed.append(run.run_id)
            log.info("resuming run %s from step %d", run.run_id, run.last_checkpoint_step)
            if trained_with != self.specs.matmul_precision:
                log.warning(
                    "run %s trained with matmul precision %s, resumes with this learner's %s",
                    run.run_id,
                    trained_with,
                    self.specs.matmul_precision,
                )
        return resumed

    def _launch(self, run: RunInfo, job: TrainJob, resume_step: int | None = None) -> None:
        """Register the run as active and start its thread (under the table's lock)."""
        active = ActiveRun(run.run_id, self.watcher_queue)
        self.table.active[run.run_id] = active
        if resume_step is not None:
            self.table.registry.set_state(run.run_id, RunState.PENDING)
        telemetry = self.telemetry.open(run)
        if telemetry.prometheus is not None:
            telemetry.prometheus.start_counting_at(resume_step or 0)
        active.last_step = resume_step or 0
        active.reported_step = run.step
        active.thread = threading.Thread(
            target=self._train, args=(active, job), name=f"a2pr-train-{run.run_id}", daemon=True
        )
        active.thread.start()
        if self.metrics is not None:
            self.metrics.active_runs.inc()

    def _train(self, active: ActiveRun, job: TrainJob) -> None:
        """The run's thread: trains here, or supervises the run's process (``run_processes``)."""
        torch.set_num_threads(1)
        state, error = RunState.FAILED, ""
        try:
            if self.ray_placement is not None:
                final_step = self._train_on_ray(active, job, self.ray_placement)
            elif self.run_processes:
                final_step = self._train_in_process(active, job)
            else:
                final_step = self._train_in_thread(active, job)
            state = self._final_state(active, final_step, job.train_config.steps)
        except RunFailed as exc:  # the run's process (or actor) reported an error, or died
            log.error("run %s failed: %s", active.run_id, exc)
            state, error = RunState.FAILED, str(exc)
        except Exception as exc:
            log.exception("run %s failed", active.run_id)
            state, error = RunState.FAILED, f"{type(exc).__name__}: {exc}"
        finally:
            self._end(active, state, error)

    @staticmethod
    def _final_state(active: ActiveRun, final_step: int, steps: int) -> RunState:
        if final_step >= steps:
            return RunState.COMPLETED
        if active.stop_requested:  # asked to stop: stays stopped, even when the learner shuts down
            return RunState.STOPPED
        # Stopped by a shutdown (to resume on restart) or otherwise, before training began
        # (final_step -1) or during it.
        return RunState.INTERRUPTED if active.shutting_down else RunState.STOPPED

    def _end(self, active: ActiveRun, state: RunState, error: str) -> None:
        """Record the run's end, free its slot, and settle its events (now, or once an
        evaluator's final results are in: a timer bounds the wait)."""
        table = self.table
        active.holds_slot = False
        try:
            table.set_state(active, state, error)
        except StorageError as exc:  # a full disk: one line; the next start marks it INTERRUPTED
            log.error("run %s: cannot record its end (%s): %s", active.run_id, state.value, exc)
        finally:
            active.ended_at = time.monotonic()
            active.done.set()
            active.checkpoints.notify()
            table.settle(active)
            with table.lock:  # settle cancels the timer under the same lock
                if not active.settled:  # an evaluator follows: wait for its report, a bounded time
                    timer = threading.Timer(table.final_results_wait_s, table.settle, args=(active, True))
                    timer.daemon = True
                    active.settle_timer = timer  # cancelled when a report settles the run first
                    timer.start()
            if self.metrics is not None:
                self.metrics.active_runs.dec()
            self.telemetry.touch(active.run_id)

    def _callbacks(self, active: ActiveRun, job: TrainJob) -> RunCallbacks:
        return RunCallbacks(self.table, self.telemetry, self.evaluations.record, active, job.train_config.steps)

    def _train_in_thread(self, active: ActiveRun, job: TrainJob) -> int:
        # A stop asked for (not a shutdown) evaluates its checkpoint in process, as a last step's.
        return train_job(
            job,
            [self._callbacks(active, job)],
            active.stop_event,
            on_running=lambda: self._set_running(active),
            evaluate_on_stop=lambda: active.stop_requested,
            trainer_factory=self.trainer_factory,
        )

    def _train_in_process(self, active: ActiveRun, job: TrainJob) -> int:
        """Start the run's process and relay its messages to the registry, telemetry and
        streams until it ends (services/learner/run_process.py)."""
        active.process = RunProcess(job, os.getpid())
        log.info("run %s trains in process %d", active.run_id, active.process.pid)
        relay = self._relay(active, job)
        return int(active.process.supervise(relay, active.stop_event.is_set, lambda: active.stop_requested))

    def _train_on_ray(self, active: ActiveRun, job: TrainJob, placement: RayPlacement) -> int:
        """Train the run in a Ray actor on the cluster and relay the messages drained from it,
        starting another actor when it dies (services/learner/ray_runs.py)."""
        run = RayRun(job, placement, active.run_id)
        active.process = run
        return run.supervise(
            self._relay(active, job), active.stop_event.is_set, lambda: active.stop_requested, self.table.poll_s
        )

    def _relay(self, active: ActiveRun, job: TrainJob) -> Callable[[tuple[Any, ...]], None]:
        """A run process's (or actor's) message to the registry, telemetry and streams."""
        callbacks = self._callbacks(active, job)

        def relay(message: tuple[Any, ...]) -> None:
            kind = message[0]
            if kind == "running":
                self._set_running(active)
            elif kind == "metrics":
                callbacks.on_metrics(int(message[1]), message[2])
            elif kind == "checkpoint":
                callbacks.on_checkpoint(int(message[1]), Path(message[2]))
            elif kind == "eval":
                callbacks.on_eval(int(message[1]), message[2])

        return relay

    def _set_running(self, active: ActiveRun) -> None:
        """PENDING -> RUNNING, unless StopTraining came first (the run stays STOPPING)."""
        with self.table.lock:  # stop_training sets STOPPING under the same lock
            if not active.stop_requested:
                self.table.set_state(active, RunState.RUNNING)

    def stop_training(self, run_id: str) -> RunInfo:
        """Ask a run to stop: it is STOPPING until its final checkpoint is written, then STOPPED.
        A no-op for an ended or stopping run."""
        table = self.table
        table.get(run_id)
        with table.lock:
            active = table.active.get(run_id)
            if active is not None and not active.done.is_set() and not active.stop_requested:
                active.stop_requested = True
                active.stop_event.set()
                table.set_state(active, RunState.STOPPING)
        return table.get_run(run_id)

    def stop_all(self, timeout: float) -> list[ActiveRun]:
        """Refuse new runs, stop every training thread (their runs become INTERRUPTED, to resume
        on restart) and wait up to ``timeout`` for them; returns the runs that were active."""
        self.shutting_down.set()
        with self.table.lock:
            actives = list(self.table.active.values())
        for active in actives:
            if not active.done.is_set():
                active.shutting_down = True
                active.stop_event.set()
        deadline = time.monotonic() + timeout
        for active in actives:
            if active.thread is not None:
                active.thread.join(max(0.0, deadline - time.monotonic()))
                if active.thread.is_alive():
                    log.warning("run %s did not stop within %.0f s", active.run_id, timeout)
        return actives
