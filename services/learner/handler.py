"""The learner's logic, free of gRPC: validation, run management, streams, evaluation records.

``LearnerHandler`` takes and returns ``services.records`` objects and raises the domain
exceptions below (each naming the offending field); ``servicer.py`` maps them to gRPC status
codes. Each run trains in its own thread; callbacks from the training thread only append to
bounded queues, write the registry and the telemetry sinks, so a slow watcher or checkpoint
consumer never blocks training.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import math
import os
import re
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import torch

from a2pr_core.checkpoint import checkpoint_path, list_checkpoints
from a2pr_core.config import (
    API_DATASET_NAME_PATTERN,
    API_DATASET_NAMES,
    AlgoConfig,
    ConfigError,
    TrainConfig,
    config_to_dict,
    short_name,
)
from a2pr_core.data.factory import catalog
from a2pr_core.data.paths import default_data_dir
from a2pr_core.envs.tasks import parse_task
from a2pr_core.evaluation import EvalReport
from a2pr_core.precision import check_matmul_precision
from a2pr_core.training import TrainingCallbacksBase
from services.learner.registry import RunRegistry, StorageError
from services.learner.run_process import RunFailed, RunProcess
from services.learner.streams import (
    CHUNK_SIZE,
    FINAL_RESULTS_WAIT_S,
    Broadcaster,
    CheckpointSignal,
    checkpoint_chunks,
)
from services.learner.train_job import TrainJob, train_job
from services.records import (
    CheckpointChunk,
    CheckpointInfo,
    EvalKind,
    EvalResult,
    RunEvent,
    RunInfo,
    RunState,
    TrainingProgress,
    TrainingSpec,
    eval_result_from_report,
    spec_field,
)
from services.telemetry.mcap_sink import McapSink, segment_paths
from services.telemetry.prometheus_sink import LearnerMetrics, PrometheusSink
from services.telemetry.sinks import FanOutSink, NullSink, TelemetrySink

log = logging.getLogger(__name__)

MAX_STEPS = 100_000_000
MAX_RESULTS_PER_REPORT = 1000
MAX_SKIPPED_PER_REPORT = 10_000
MAX_PAGE_SIZE = 1000
_RUN_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
_DATASET_NAME = re.compile(API_DATASET_NAME_PATTERN)
_DATASET_SUFFIXES = (".hdf5", ".h5", ".npz")
# An absolute POSIX path of two or more parts; group 1 is its last part.
_ABSOLUTE_PATH = re.compile(r"(?<![\w.~<>:/-])/(?:[^\s'\"/:,()]+/)+([^\s'\"/:,()]*)")

# Registers a function to call when a stream's caller goes away (gRPC: ``context.add_callback``).
OnEnd = Callable[[Callable[[], None]], object] | None


class LearnerError(Exception):
    """A request the learner refuses; ``field`` names the offending request field."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{short_name(field)}: {message}")  # a field name echoed from a request, cut
        self.field = field


class InvalidArgument(LearnerError):
    """A malformed request (gRPC INVALID_ARGUMENT)."""


class NotFound(LearnerError):
    """An unknown run or dataset (gRPC NOT_FOUND)."""


class ResourceExhausted(LearnerError):
    """Too many active runs (gRPC RESOURCE_EXHAUSTED)."""


@dataclasses.dataclass(frozen=True)
class ResolvedSpec:
    """A validated spec: the core's TrainConfig, the resolved algorithm config and the dataset."""

    train_config: TrainConfig
    algo_config: AlgoConfig  # train_config.algo_config(), resolved once, here
    dataset_source: str  # a file path under the data directory, or a factory name


class _ActiveRun:
    """A run with a training thread in this learner process."""

    def __init__(self, run_id: str, watcher_queue: int) -> None:
        self.run_id = run_id
        self.stop_event = threading.Event()
        self.done = threading.Event()
        # Counts against max_active_runs; cleared before the final state is published, so a
        # client that reads STOPPED or COMPLETED finds the slot free (done is set just after).
        self.holds_slot = True
        self.shutting_down = False
        self.events = Broadcaster(watcher_queue)
        self.checkpoints = CheckpointSignal()
        self.thread: threading.Thread | None = None
        self.process: Any = None  # services.learner.run_process.RunProcess when the run has its own
        self.last_step = 0
        self.last_time = time.monotonic()
        # The furthest step the run has shown (GetRun, ListRuns, WatchRun): a resumed run trains
        # again from its checkpoint up to it, and those replayed steps are not shown as progress.
        self.reported_step = 0
        self.stop_requested = False  # StopTraining was asked (the run is STOPPING, then STOPPED)
        # Whether an evaluator follows the run: checkpoint streams open now, and whether one was
        # sent the final checkpoint. WatchRun waits for the final results only then.
        self.checkpoint_streams = 0
        self.final_sent = False
        self.waited = False  # the run's events stayed open after it ended, for the final results
        # ReportEvaluation calls recording results now: the run's watchers wait for all of a
        # report's results, even when its final step's first one already counts as the outcome.
        self.reports_in_flight = 0
        self.settled = False  # the run's events are closed: WatchRun streams end
        self.ended_at: float | None = None  # monotonic time the run ended (its telemetry closes after)
        self.settle_timer: threading.Timer | None = None  # ends the wait for final results


class _RunTelemetry:
    """One run's open sinks, kept open after training ends so late evaluation results land."""

    def __init__(self, sink: TelemetrySink, prometheus: PrometheusSink | None) -> None:
        self.sink = sink
        self.prometheus = prometheus
        self.last_used = time.monotonic()


class _RunCallbacks(TrainingCallbacksBase):
    """The core Trainer's callbacks for one run; they run on the training thread and only
    append to queues, write the registry and the telemetry sinks."""

    def __init__(self, handler: LearnerHandler, active: _ActiveRun, total_steps: int) -> None:
        self.handler = handler
        self.active = active
        self.total_steps = total_steps

    def on_metrics(self, step: int, metrics: dict[str, float]) -> None:
        self.handler._on_progress(self.active, step, self.total_steps, metrics)

    def on_checkpoint(self, step: int, path: Path) -> None:
        self.handler._on_checkpoint(self.active, step, Path(path))

    def on_eval(self, step: int, report: EvalReport) -> None:
        result = eval_result_from_report(report, evaluator="learner")
        self.handler._record_results(self.active.run_id, [result])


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
    ) -> None:
        # Each run's scalars also as TensorBoard event files under tensorboard_dir/RUN_ID (None: not).
        self.tensorboard_dir = Path(tensorboard_dir).resolve() if tensorboard_dir is not None else None
        self.device = device  # every run trains on the learner's device (cpu, cuda, cuda:N)
        # and with its float32 matmul precision (process-wide in torch, so not a per-run choice)
        self.matmul_precision = check_matmul_precision(matmul_precision)
        self.root_dir = Path(root_dir).resolve()
        self.data_dir = Path(data_dir).resolve() if data_dir is not None else default_data_dir().resolve()
        self.runs_dir = self.root_dir / "runs"
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self.registry = RunRegistry(self.root_dir / "registry.sqlite")
        self.metrics = metrics
        self.max_active_runs = max_active_runs
        self.max_steps = max_steps
        self.watcher_queue = watcher_queue
        self.chunk_size = chunk_size
        self.mcap = mcap
        self.make_missing_datasets = make_missing_datasets
        self.telemetry_linger_s = telemetry_linger_s
        self.poll_s = poll_s
        if not (math.isfinite(final_results_wait_s) and final_results_wait_s >= 0):
            raise ValueError(f"final_results_wait_s: expected a finite number >= 0, got {final_results_wait_s!r}")
        self.final_results_wait_s = final_results_wait_s
        # Telemetry of ended runs (MCAP file and its flush thread, Prometheus series): that of the
        # newest finished_telemetry_keep stays open until telemetry_linger_s after its last use.
        self.finished_telemetry_keep = finished_telemetry_keep
        self._trainer_factory = trainer_factory
        # Each run in its own process (services/learner/run_process.py); a trainer_factory
        # (tests' stand-ins, not picklable) trains in a thread of this process as before.
        self.run_processes = run_processes and trainer_factory is None
        self.max_streams = max_streams
        self._open_streams = 0
        self._lock = threading.RLock()
        self._active: dict[str, _ActiveRun] = {}
        self._telemetry: dict[str, _RunTelemetry] = {}
        self._closing = threading.Event()  # set last in close(): ends the streams
        self._shutting_down = threading.Event()  # set first in close(): refuses new runs
        self._janitor = threading.Thread(target=self._close_idle_telemetry, name="a2pr-telemetry-janitor", daemon=True)
        self._janitor.start()

    # ------------------------------------------------------------------------- validation

    def run_dir(self, run_id: str) -> Path:
        return self.runs_dir / run_id

    def validate_spec(self, spec: TrainingSpec) -> ResolvedSpec:
        """Check every field of ``spec``; raise InvalidArgument/NotFound naming it.

        The checks are ``TrainConfig``'s (the core's one definition of each setting: bounds,
        choices, finite numbers, the algorithm's hyperparameters), plus only this service's
        own policy: its step limit, the dataset sandbox (a file of the data directory or a
        factory name) and a dataset that fits the task.
        """
        values: dict[str, Any] = {}
        for f in TrainConfig.api_fields():
            value = getattr(spec, spec_field(f.name))
            if value is not None:  # None: the default
                values[f.name] = value
        if isinstance(values.get("algo"), str):
            values["algo"] = values["algo"].lower()
        if isinstance(values.get("task"), str):
            with contextlib.suppress(ValueError):
                values["task"] = parse_task(values["task"]).name
        values["noise_sigmas"] = tuple(values.get("noise_sigmas", ()))
        values["overrides"] = dict(values.get("overrides", {}))
        # The training process's own settings are the learner's.
        values.update(device=self.device, matmul_precision=self.matmul_precision, threads=1)
        try:
            cfg = TrainConfig(**values)
            algo_config = cfg.algo_config()
        except ConfigError as exc:
            raise InvalidArgument(f"spec.{spec_field(exc.field)}", exc.message) from None
        _check_int("spec.steps", cfg.steps, minimum=1, maximum=self.max_steps)  # this learner's limit
        source = self._resolve_dataset(cfg.dataset_name, cfg.dataset_size)
        self._check_dataset_fits(source, cfg)
        train_config = dataclasses.replace(cfg, dataset=source)
        return ResolvedSpec(train_config, algo_config, source)

    def _check_dataset_fits(self, source: str, cfg: TrainConfig) -> None:
        """Refuse a dataset made for another environment than the task's, before the run starts."""
        task = parse_task(cfg.task)
        if not Path(source).is_absolute():  # a factory name: the catalog knows its environment
            env_id = catalog.dataset_info(source).env_id
            if env_id != task.env_id:
                raise InvalidArgument(
                    "spec.dataset", f"dataset {source!r} is for {env_id}; task {task.name!r} evaluates on {task.env_id}"
                )
            return
        name = Path(source).name
        try:
            obs_dim, act_dim = dataset_dims(Path(source))
        except Exception:
            return
        want_obs, want_act = env_dims(task.env_id)
        if (obs_dim, act_dim) != (want_obs, want_act):
            raise InvalidArgument(
                "spec.dataset",
                f"dataset file {name!r} has observations of size {obs_dim} and actions of size {act_dim}; task "
                f"{task.name!r} ({task.env_id}) needs {want_obs} and {want_act}",
            )

    def _resolve_dataset(self, name: str, size: int = 0) -> str:
        """A dataset name -> a file under the data directory or a known factory name."""
        field = "spec.dataset"
        if not isinstance(name, str) or not _DATASET_NAME.fullmatch(name) or ".." in name:
            raise InvalidArgument(
                field,
                f"expected {API_DATASET_NAMES}, got {_short(name)}",
            )
        candidates = [self.data_dir / name]
        if not name.lower().endswith(_DATASET_SUFFIXES):
            candidates += [self.data_dir / f"{name}{suffix}" for suffix in _DATASET_SUFFIXES]
        for path in candidates:
            resolved = path.resolve()
            if resolved.is_file() and resolved.is_relative_to(self.data_dir):
                if size:
                    raise InvalidArgument(
                        "spec.dataset_size", f"applies to factory datasets only; {name!r} is a file, used whole"
                    )
                return str(resolved)
        if name.lower().endswith(_DATASET_SUFFIXES):
            raise NotFound(field, f"no dataset file {name!r} in the learner's data directory")
        try:
            path = Path(catalog.dataset_path(name, self.data_dir, size=size or None))
        except (ValueError, KeyError, FileNotFoundError):
            raise NotFound(
                field, f"no dataset {name!r}: neither a file in the learner's data directory nor a factory name"
            ) from None
        if not path.is_file() and not self.make_missing_datasets:
            size_flag = f" --size {size}" if size else ""
            raise NotFound(field, f"dataset {name!r} has not been made yet (a2pr data make {name}{size_flag})")
        return name

    # ------------------------------------------------------------------------------ runs

    def start_training(self, spec: TrainingSpec) -> RunInfo:
        resolved = self.validate_spec(spec)
        with self._lock:
            if self._shutting_down.is_set() or self._closing.is_set():
                raise ResourceExhausted("server", "the learner is shutting down")
            active_count = sum(1 for a in self._active.values() if a.holds_slot)
            if active_count >= self.max_active_runs:
                raise ResourceExhausted(
                    "spec",
                    f"{active_count} runs are active, the learner's limit is {self.max_active_runs}; stop one or wait",
                )
            cfg = resolved.train_config
            run_id = f"{time.strftime('%Y%m%d-%H%M%S')}-{cfg.algo}-{cfg.task}-{uuid.uuid4().hex[:6]}"
            run = self.registry.create_run(
                run_id, spec, config_to_dict(cfg), config_to_dict(resolved.algo_config), total_steps=cfg.steps
            )
            job = self._job(run_id, cfg, resolved.algo_config, resolved.dataset_source, spec.evaluate_in_learner)
            self._launch(run, job)
        return self.get_run(run_id)

    def resume_interrupted(self) -> list[str]:
        """Restart INTERRUPTED runs from their newest checkpoints, oldest first, as many as
        ``max_active_runs`` leaves room for; returns their ids. The others stay INTERRUPTED
        (a later start with room resumes them)."""
        runs, _ = self.registry.list(states=[RunState.INTERRUPTED], limit=MAX_PAGE_SIZE)
        resumed: list[str] = []
        for n, run in enumerate(reversed(runs)):  # the registry lists newest first
            with self._lock:
                room = self.max_active_runs - sum(1 for a in self._active.values() if a.holds_slot)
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
                values["matmul_precision"] = self.matmul_precision
                cfg = TrainConfig(**values)
                algo_config = cfg.algo_config()
            except Exception as exc:  # a registry row from an incompatible version
                self.registry.set_state(run.run_id, RunState.FAILED, f"cannot resume: {exc}")
                continue
            with self._lock:
                resume_step = max(run.last_checkpoint_step, 0)  # where the trainer picks up
                job = self._job(run.run_id, cfg, algo_config, cfg.dataset, run.spec.evaluate_in_learner)
                self._launch(run, job, resume_step=resume_step)
            resumed.append(run.run_id)
            log.info("resuming run %s from step %d", run.run_id, run.last_checkpoint_step)
            if trained_with != self.matmul_precision:
                log.warning(
                    "run %s trained with matmul precision %s, resumes with this learner's %s",
                    run.run_id,
                    trained_with,
                    self.matmul_precision,
                )
        return resumed

    def _job(
        self, run_id: str, cfg: TrainConfig, algo_config: AlgoConfig, dataset_source: str, evaluate: bool
    ) -> TrainJob:
        return TrainJob(
            train_config=cfg,
            algo_config=algo_config,
            dataset_source=dataset_source,
            data_dir=self.data_dir,
            make_missing_datasets=self.make_missing_datasets,
            run_dir=self.run_dir(run_id),
            evaluate=evaluate,
        )

    def _launch(self, run: RunInfo, job: TrainJob, resume_step: int | None = None) -> None:
        active = _ActiveRun(run.run_id, self.watcher_queue)
        self._active[run.run_id] = active
        if resume_step is not None:
            self.registry.set_state(run.run_id, RunState.PENDING)
        telemetry = self._open_telemetry(run)
        if telemetry.prometheus is not None:
            telemetry.prometheus.start_counting_at(resume_step or 0)
        active.last_step = resume_step or 0
        active.reported_step = run.step
        active.thread = threading.Thread(
            target=self._train,
            args=(active, job),
            name=f"a2pr-train-{run.run_id}",
            daemon=True,
        )
        active.thread.start()
        if self.metrics is not None:
            self.metrics.active_runs.inc()

    def _train(self, active: _ActiveRun, job: TrainJob) -> None:
        """The run's thread: trains here, or supervises the run's process (``run_processes``)."""
        torch.set_num_threads(1)
        run_id = active.run_id
        state, error = RunState.FAILED, ""
        try:
            if self.run_processes:
                final_step = self._train_in_process(active, job)
            else:
                final_step = self._train_in_thread(active, job)
            if final_step >= job.train_config.steps:
                state = RunState.COMPLETED
            elif active.stop_requested:  # asked to stop: stays stopped, even when the learner shuts down
                state = RunState.STOPPED
            elif final_step < 0:  # stopped before training began
                state = RunState.INTERRUPTED if active.shutting_down else RunState.STOPPED
            elif active.shutting_down:
                state = RunState.INTERRUPTED
            else:
                state = RunState.STOPPED
        except RunFailed as exc:  # the run's process reported an error, or died
            log.error("run %s failed: %s", run_id, exc)
            state, error = RunState.FAILED, str(exc)
        except Exception as exc:
            log.exception("run %s failed", run_id)
            state, error = RunState.FAILED, f"{type(exc).__name__}: {exc}"
        finally:
            active.holds_slot = False
            try:
                self._set_state(active, state, error)
            except StorageError as exc:  # a full disk: one line; the next start marks it INTERRUPTED
                log.error("run %s: cannot record its end (%s): %s", run_id, state.value, exc)
            finally:
                active.ended_at = time.monotonic()
                active.done.set()
                active.checkpoints.notify()
                self._settle(active)
                with self._lock:  # _settle cancels the timer under the same lock
                    if not active.settled:  # an evaluator follows: wait for its report, a bounded time
                        timer = threading.Timer(self.final_results_wait_s, self._settle, args=(active, True))
                        timer.daemon = True
                        active.settle_timer = timer  # cancelled when a report settles the run first
                        timer.start()
                if self.metrics is not None:
                    self.metrics.active_runs.dec()
                with self._lock:
                    if self._telemetry.get(run_id) is not None:
                        self._telemetry[run_id].last_used = time.monotonic()

    def _train_in_thread(self, active: _ActiveRun, job: TrainJob) -> int:
        # A stop asked for (not a shutdown) evaluates its checkpoint in process, as a last step's.
        return train_job(
            job,
            [_RunCallbacks(self, active, job.train_config.steps)],
            active.stop_event,
            on_running=lambda: self._set_running(active),
            evaluate_on_stop=lambda: active.stop_requested,
            trainer_factory=self._trainer_factory,
        )

    def _train_in_process(self, active: _ActiveRun, job: TrainJob) -> int:
        """Start the run's process and relay its messages to the registry, telemetry and
        streams until it ends (services/learner/run_process.py)."""
        active.process = RunProcess(job, os.getpid())
        log.info("run %s trains in process %d", active.run_id, active.process.pid)
        callbacks = _RunCallbacks(self, active, job.train_config.steps)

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

        return int(active.process.supervise(relay, active.stop_event.is_set, lambda: active.stop_requested))

    def _set_running(self, active: _ActiveRun) -> None:
        """PENDING -> RUNNING, unless StopTraining came first (the run stays STOPPING)."""
        with self._lock:  # stop_training sets STOPPING under the same lock
            if not active.stop_requested:
                self._set_state(active, RunState.RUNNING)

    # -------------------------------------------------------------- the end of a run's events

    def _awaits_final_results(self, active: _ActiveRun) -> bool:
        """Whether an ended run's watchers wait for its final checkpoint's results.

        The rule (docs/service.md): they wait when the run wrote a checkpoint, did not fail,
        an evaluator follows it (a StreamCheckpoints stream of the run is open, or one was sent
        the final checkpoint) and neither a result nor a skip is recorded for its final step.
        A run that evaluated in the learner recorded its final results before it ended, so it
        waits only when an evaluator also follows it and the learner did not evaluate that step
        (a stopped run). ``_settle(force=True)`` ends the wait after ``final_results_wait_s``.
        """
        if active.reports_in_flight > 0:
            return True
        run = self.registry.get(active.run_id)
        if run is None or run.state is RunState.FAILED or run.last_checkpoint_step < 0:
            return False
        if active.checkpoint_streams <= 0 and not active.final_sent:
            return False
        return not self.registry.has_outcome(active.run_id, run.last_checkpoint_step)

    def _settle(self, active: _ActiveRun, force: bool = False) -> None:
        """Close an ended run's events (which ends its WatchRun streams) once its final results
        are in, or at once with ``force``; a no-op while it trains or after it was closed."""
        with self._lock:
            if active.settled or not active.done.is_set():
                return
            if not force and not self._closing.is_set() and self._awaits_final_results(active):
                active.waited = True
                return
            active.settled = True
            timer, active.settle_timer = active.settle_timer, None
        if timer is not None:  # its thread would otherwise sleep out final_results_wait_s
            timer.cancel()
        if active.waited:  # the run's record once more, with its final results
            run = self.registry.get(active.run_id)
            if run is not None:
                active.events.publish(RunEvent(run=self._with_files(run)))
            if force:
                log.info(
                    "run %s: no final results %.0f s after it ended; its watchers end",
                    active.run_id,
                    self.final_results_wait_s,
                )
        active.events.close()

    def _set_state(self, active: _ActiveRun, state: RunState, error: str = "") -> None:
        self.registry.set_state(active.run_id, state, error)
        run = self.registry.get(active.run_id)
        if run is not None:
            active.events.publish(RunEvent(run=self._with_files(run)))

    # ------------------------------------------------------------------ training callbacks

    def _on_progress(self, active: _ActiveRun, step: int, total: int, metrics: Mapping[str, float]) -> None:
        now = time.monotonic()
        elapsed = now - active.last_time
        clean = {str(k): float(v) for k, v in metrics.items() if isinstance(v, (int, float))}
        measured = clean.pop("steps_per_second", None)  # the trainer's own figure, when it gives one
        if measured is not None:
            rate = measured
        else:
            rate = (step - active.last_step) / elapsed if elapsed > 0 and step > active.last_step else 0.0
        active.last_step, active.last_time = step, now
        progress = TrainingProgress(step=step, total_steps=total, steps_per_second=rate, metrics=clean)
        self.registry.update_progress(active.run_id, step, rate, clean)  # its step: the furthest reached
        if step > active.reported_step:  # not a step a resumed run trains again
            active.reported_step = step
            active.events.publish(RunEvent(progress=progress))
        self._telemetry_for(active.run_id).sink.on_metrics(progress)

    def _on_checkpoint(self, active: _ActiveRun, step: int, path: Path) -> None:
        try:
            st = path.stat()
            info = CheckpointInfo(step=step, size_bytes=st.st_size, written_at=st.st_mtime, file_name=path.name)
        except OSError:
            info = CheckpointInfo(step=step, size_bytes=0, written_at=time.time(), file_name=path.name)
        # Durable records first (registry, MCAP flush), then tell streams and watchers.
        self.registry.update_checkpoint(active.run_id, step)
        self._telemetry_for(active.run_id).sink.on_checkpoint(info)
        active.checkpoints.notify()
        active.events.publish(RunEvent(checkpoint=info))

    # --------------------------------------------------------------------------- telemetry

    def _open_telemetry(self, run: RunInfo) -> _RunTelemetry:
        with self._lock:
            existing = self._telemetry.get(run.run_id)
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
                    sinks.append(McapSink(self.run_dir(run.run_id), run))
                except OSError:
                    log.exception("run %s: cannot open its MCAP file; telemetry goes to Prometheus only", run.run_id)
            if self.tensorboard_dir is not None:
                from services.telemetry.tensorboard_sink import TensorBoardSink

                try:
                    sinks.append(TensorBoardSink(self.tensorboard_dir, run.run_id))
                except OSError as exc:  # a full or read-only disk: the run trains, its other sinks write
                    log.error("run %s: no TensorBoard events (%s)", run.run_id, exc)
            telemetry = _RunTelemetry(FanOutSink(sinks) if sinks else NullSink(), prometheus)
            self._telemetry[run.run_id] = telemetry
            return telemetry

    def _telemetry_for(self, run_id: str) -> _RunTelemetry:
        with self._lock:
            telemetry = self._telemetry.get(run_id)
            if telemetry is not None:
                telemetry.last_used = time.monotonic()
                return telemetry
        run = self.registry.get(run_id)
        assert run is not None
        return self._open_telemetry(run)

    def _close_idle_telemetry(self) -> None:
        """Every 5 s: close the telemetry (MCAP segment, Prometheus series) of ended runs unused
        for ``telemetry_linger_s``, and of settled ended runs older than the newest
        ``finished_telemetry_keep``; forget the in-memory state of a closed, settled run. So
        the files, threads, series and memory one learner holds stay bounded however many runs
        it trains (a late result reopens a run's telemetry: a new segment)."""
        while not self._closing.wait(5.0):
            now = time.monotonic()
            with self._lock:
                ended = sorted(
                    (
                        (a.ended_at, run_id)
                        for run_id, a in self._active.items()
                        if a.ended_at is not None and a.settled and run_id in self._telemetry
                    ),
                    reverse=True,
                )
                excess = {run_id for _, run_id in ended[self.finished_telemetry_keep :]}
                idle = [
                    run_id
                    for run_id, t in self._telemetry.items()
                    if run_id in excess
                    or (
                        now - t.last_used > self.telemetry_linger_s
                        and (run_id not in self._active or self._active[run_id].done.is_set())
                    )
                ]
                closing = [self._telemetry.pop(run_id) for run_id in idle]
                for run_id in idle:
                    active = self._active.get(run_id)
                    if active is not None and active.settled:
                        del self._active[run_id]  # ended and settled: the registry has the rest
            for t in closing:
                t.sink.close()

    # ------------------------------------------------------------------------------- reads

    def _get(self, run_id: str) -> RunInfo:
        if not isinstance(run_id, str) or not _RUN_ID.fullmatch(run_id):
            raise InvalidArgument("run_id", f"expected a run id (letters, digits, '.', '_', '-'), got {_short(run_id)}")
        run = self.registry.get(run_id)
        if run is None:
            raise NotFound("run_id", f"no run {run_id!r}")
        return run

    def _with_files(self, run: RunInfo) -> RunInfo:
        """The run as clients see it: its MCAP files, and no server path in its error or its
        resolved config (a dataset file is named relative to the data directory)."""
        files = tuple(str(p.relative_to(self.root_dir)) for p in segment_paths(self.run_dir(run.run_id)))
        train_config = dict(run.train_config)
        dataset = train_config.get("dataset")
        if isinstance(dataset, str) and dataset.startswith("/"):
            path = Path(dataset)
            train_config["dataset"] = (
                str(path.relative_to(self.data_dir)) if path.is_relative_to(self.data_dir) else path.name
            )
        return dataclasses.replace(run, mcap_files=files, error=self.client_text(run.error), train_config=train_config)

    def client_text(self, text: str) -> str:
        """``text`` without the server's paths: the data and root directories by name, any other
        absolute path by its file name."""
        if not text:
            return text
        for directory, name in ((self.data_dir, "<data_dir>"), (self.root_dir, "<root>")):
            text = text.replace(str(directory), name)
        return _ABSOLUTE_PATH.sub(lambda m: m.group(1), text)

    def get_run(self, run_id: str) -> RunInfo:
        return self._with_files(self._get(run_id))

    def list_runs(
        self, states: Sequence[RunState] = (), page_size: int = 0, page_token: str = ""
    ) -> tuple[list[RunInfo], str]:
        limit, offset = _page(page_size, page_token, "ListRuns")
        runs, more = self.registry.list(states, limit=limit, offset=offset)
        return [self._with_files(r) for r in runs], (str(offset + limit) if more else "")

    def list_evaluations(
        self, run_id: str, from_step: int = 0, page_size: int = 0, page_token: str = ""
    ) -> tuple[list[EvalResult], list[int], str]:
        """A page of the run's recorded results with step >= from_step, the skipped steps (first
        page only) and the next page's token ("" on the last)."""
        self._get(run_id)
        _check_int("from_step", from_step, minimum=0, maximum=self.max_steps)
        limit, offset = _page(page_size, page_token, "ListEvaluations")
        results, more = self.registry.evaluations_page(run_id, from_step, limit=limit, offset=offset)
        skipped = self.registry.skipped(run_id, from_step) if offset == 0 else []
        return results, skipped, (str(offset + limit) if more else "")

    def stop_training(self, run_id: str) -> RunInfo:
        """Ask a run to stop: it is STOPPING until its final checkpoint is written, then STOPPED.
        A no-op for an ended or stopping run."""
        self._get(run_id)
        with self._lock:
            active = self._active.get(run_id)
            if active is not None and not active.done.is_set() and not active.stop_requested:
                active.stop_requested = True
                active.stop_event.set()
                self._set_state(active, RunState.STOPPING)
        return self.get_run(run_id)

    # ----------------------------------------------------------------------------- streams

    @contextlib.contextmanager
    def _stream_slot(self) -> Iterator[None]:
        """Each open stream holds a server thread; past ``max_streams`` new streams are refused
        so that unary calls always find a thread."""
        with self._lock:
            if self._open_streams >= self.max_streams:
                raise ResourceExhausted(
                    "streams", f"{self._open_streams} streams are open, the learner's limit is {self.max_streams}"
                )
            self._open_streams += 1
        if self.metrics is not None:
            self.metrics.watchers.inc()
        try:
            yield
        finally:
            with self._lock:
                self._open_streams -= 1
            if self.metrics is not None:
                self.metrics.watchers.dec()

    def watch_run(
        self,
        run_id: str,
        include_history: bool = False,
        is_active: Callable[[], bool] = lambda: True,
        on_end: OnEnd = None,
    ) -> Iterator[RunEvent]:
        """The run's snapshot, optionally its recorded results, then its live events until it ends.

        ``is_active`` says whether the caller is still there; ``on_end`` (gRPC's
        ``context.add_callback``) registers a function to call when it goes away, which wakes
        the stream at once instead of at its next poll, so a cancelled stream frees its slot
        immediately.
        """
        self._get(run_id)
        with self._lock:
            active = self._active.get(run_id)
        with self._stream_slot():
            yield from self._watch(run_id, active, include_history, is_active, on_end)

    def _watch(
        self,
        run_id: str,
        active: _ActiveRun | None,
        include_history: bool,
        is_active: Callable[[], bool],
        on_end: OnEnd,
    ) -> Iterator[RunEvent]:
        sub = active.events.subscribe() if active is not None else None
        if sub is not None and on_end is not None:
            on_end(sub.wake)
        try:
            yield RunEvent(run=self.get_run(run_id))
            if include_history:
                for result in self.registry.evaluations(run_id):
                    yield RunEvent(evaluation=result)
            if sub is None:
                return
            while is_active() and not self._closing.is_set():
                events, dropped, closed = sub.get(self.poll_s)
                for i, event in enumerate(events):
                    yield dataclasses.replace(event, dropped_events=dropped) if i == 0 and dropped else event
                if closed:
                    return
        finally:
            if sub is not None and active is not None:
                active.events.unsubscribe(sub)

    def stream_checkpoints(
        self,
        run_id: str,
        from_step: int = 0,
        existing_only: bool = False,
        latest_only: bool = False,
        is_active: Callable[[], bool] = lambda: True,
        on_end: OnEnd = None,
    ) -> Iterator[CheckpointChunk]:
        """The run's checkpoint files with step >= from_step as chunks (see learner.proto);
        ``is_active`` and ``on_end`` as in ``watch_run``."""
        run = self._get(run_id)
        _check_int("from_step", from_step, minimum=0, maximum=self.max_steps)
        ckpt_dir = self.run_dir(run_id) / "checkpoints"
        with self._lock:
            active = self._active.get(run_id)
        if active is not None and on_end is not None:
            on_end(active.checkpoints.notify)  # a spurious wake only re-reads the directory
        sent_up_to = from_step - 1
        generation = -1
        with self._stream_slot(), self._counted(active, "checkpoint_streams"):
            while is_active() and not self._closing.is_set():
                ended = active is None or active.done.is_set()
                if active is not None:
                    generation = active.checkpoints.generation
                if active is not None and active.stop_requested and not ended:
                    # Stopping: its newest checkpoint is the final one once the run has ended.
                    active.checkpoints.wait(generation, self.poll_s)
                    continue
                pending = [(s, p) for s, p in list_checkpoints(ckpt_dir) if s > sent_up_to]
                if pending:
                    index = len(pending) - 1 if latest_only else 0
                    step, path = pending[index]
                    skipped = [s for s, _ in pending[:index]]
                    final = step >= run.total_steps or (ended and index == len(pending) - 1)
                    try:
                        for chunk in checkpoint_chunks(path, step, skipped, final, self.chunk_size):
                            if self.metrics is not None:
                                self.metrics.stream_bytes.inc(len(chunk.data))
                            yield chunk
                        if final and active is not None:
                            active.final_sent = True
                    except FileNotFoundError:
                        log.info("run %s: checkpoint %d was removed before it could be streamed", run_id, step)
                    sent_up_to = step
                    continue
                if ended or existing_only:
                    return
                assert active is not None
                active.checkpoints.wait(generation, self.poll_s)

    @contextlib.contextmanager
    def _counted(
        self, active: _ActiveRun | None, counter: Literal["checkpoint_streams", "reports_in_flight"]
    ) -> Iterator[None]:
        """Counts a call in ``active.<counter>`` while it runs: ``checkpoint_streams`` (an
        evaluator following the run) or ``reports_in_flight`` (a report recording results),
        both read by ``_awaits_final_results``; when it ends, an ended run's watchers may stop
        waiting."""
        if active is None:
            yield
            return
        with self._lock:
            setattr(active, counter, getattr(active, counter) + 1)
        try:
            yield
        finally:
            with self._lock:
                setattr(active, counter, getattr(active, counter) - 1)
            self._settle(active)

    # -------------------------------------------------------------------------- evaluation

    def report_evaluation(
        self, run_id: str, results: Sequence[EvalResult], skipped_steps: Sequence[int] = ()
    ) -> tuple[int, int]:
        """Record results (idempotent by run, step, kind, sigma) and skipped checkpoints;
        returns (newly recorded, duplicates)."""
        run = self._get(run_id)
        if len(results) > MAX_RESULTS_PER_REPORT:
            raise InvalidArgument("results", f"at most {MAX_RESULTS_PER_REPORT} results per call, got {len(results)}")
        if len(skipped_steps) > MAX_SKIPPED_PER_REPORT:
            raise InvalidArgument(
                "skipped_steps", f"at most {MAX_SKIPPED_PER_REPORT} per call, got {len(skipped_steps)}"
            )
        last = run.last_checkpoint_step
        for i, r in enumerate(results):
            _check_result(f"results[{i}]", r, last)
        for i, step in enumerate(skipped_steps):
            _check_int(f"skipped_steps[{i}]", step, minimum=0, maximum=run.total_steps)
        for i, step in enumerate(skipped_steps):
            _check_checkpoint_step(f"skipped_steps[{i}]", step, last)
        with self._lock:
            active = self._active.get(run_id)
        # At its end an ended run's watchers, which may have waited for these, settle.
        with self._counted(active, "reports_in_flight"):
            recorded, duplicates = self._record_results(run_id, results)
            if skipped_steps:
                new = self.registry.add_skipped(run_id, skipped_steps)
                if new:
                    self._telemetry_for(run_id).sink.on_skipped(list(skipped_steps)[:new])
        return recorded, duplicates

    def _record_results(self, run_id: str, results: Sequence[EvalResult]) -> tuple[int, int]:
        recorded = duplicates = 0
        with self._lock:
            active = self._active.get(run_id)
        for result in results:
            if not self.registry.add_evaluation(run_id, result):
                duplicates += 1
                continue
            recorded += 1
            if active is not None:
                active.events.publish(RunEvent(evaluation=result))
            telemetry = self._telemetry_for(run_id)
            if telemetry.prometheus is not None:
                self._note_checkpoint_time(run_id, result.step, telemetry.prometheus)
            telemetry.sink.on_eval(result)
        return recorded, duplicates

    def _note_checkpoint_time(self, run_id: str, step: int, sink: PrometheusSink) -> None:
        try:
            sink.checkpoint_written_at(
                step, checkpoint_path(self.run_dir(run_id) / "checkpoints", step).stat().st_mtime
            )
        except OSError:
            pass

    def evaluations(self, run_id: str) -> list[EvalResult]:
        self._get(run_id)
        return self.registry.evaluations(run_id)

    # ---------------------------------------------------------------------------- shutdown

    def close(self, timeout: float = 30.0) -> None:
        """Stop every training thread (their runs become INTERRUPTED, to resume on restart),
        end the streams, close telemetry files and the registry."""
        self._shutting_down.set()
        with self._lock:
            actives = list(self._active.values())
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
        if actives:
            # The runs have ended: give open streams one more poll to send the final Run event
            # and the checkpoint written at shutdown, then end every stream.
            time.sleep(min(2 * self.poll_s, 1.0))
        self._closing.set()
        for active in actives:
            self._settle(active, force=True)
        with self._lock:
            telemetry = list(self._telemetry.values())
            self._telemetry.clear()
        for t in telemetry:
            t.sink.close()
        self._janitor.join(timeout=1.0)
        self.registry.close()


def _page(page_size: int, page_token: str, rpc: str) -> tuple[int, int]:
    """(limit, offset) of a paged request: page_size 0..MAX_PAGE_SIZE (0: 100), and the token
    an earlier page of ``rpc`` returned (an offset)."""
    if page_size < 0 or page_size > MAX_PAGE_SIZE:
        raise InvalidArgument("page_size", f"expected 0..{MAX_PAGE_SIZE}, got {page_size}")
    if page_token and (not (page_token.isascii() and page_token.isdigit()) or len(page_token) > 12):
        raise InvalidArgument("page_token", f"expected a next_page_token from {rpc}, got {_short(page_token)}")
    return page_size or 100, int(page_token) if page_token else 0


@functools.lru_cache(maxsize=32)
def env_dims(env_id: str) -> tuple[int, int]:
    """Observation and action sizes of an environment (made once per learner and env id)."""
    from a2pr_core.envs.tasks import make_env

    env = make_env(env_id)
    try:
        obs, act = env.observation_space.shape, env.action_space.shape
        assert obs is not None and act is not None
        return int(math.prod(obs)), int(math.prod(act))
    finally:
        env.close()


def dataset_dims(path: Path) -> tuple[int, int]:
    """Observation and action sizes of a D4RL-layout file, from its headers (no data is read)."""
    if path.suffix.lower() == ".npz":
        import zipfile

        import numpy as np

        dims = []
        with zipfile.ZipFile(path) as z:
            for key in ("observations", "actions"):
                with z.open(f"{key}.npy") as fh:
                    if np.lib.format.read_magic(fh) == (1, 0):
                        shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
                    else:  # 2.0, or 3.0 (a UTF-8 header, ASCII for these arrays): a 4-byte length
                        shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
                    if dtype.hasobject:  # no sizes to compare: the run's loader refuses it, saying why
                        raise ValueError(f"{key}: an object array")
                    dims.append(int(math.prod(shape[1:])) if len(shape) > 1 else 1)
        return dims[0], dims[1]
    import h5py

    with h5py.File(path, "r") as f:
        obs, act = f["observations"].shape, f["actions"].shape
    return int(math.prod(obs[1:])) if len(obs) > 1 else 1, int(math.prod(act[1:])) if len(act) > 1 else 1


# The figures each kind of result carries (the others must be absent).
_KIND_FIELDS: dict[EvalKind, tuple[str, ...]] = {
    EvalKind.RETURNS: ("mean_return", "std_return", "normalized_score"),
    EvalKind.NOISY: ("mean_return", "std_return", "normalized_score"),
    EvalKind.VALUE: ("q_estimate_mean", "mc_true_mean", "value_error_mean"),
}
_RESULT_FIGURES = (
    "mean_return",
    "std_return",
    "normalized_score",
    "q_estimate_mean",
    "mc_true_mean",
    "value_error_mean",
)
MAX_EXTRA = 64
MAX_NAME = 128


def _check_checkpoint_step(field: str, step: int, last_checkpoint_step: int) -> None:
    """A reported step must be one the run has checkpointed (evaluators evaluate checkpoints)."""
    if last_checkpoint_step < 0:
        raise InvalidArgument(field, f"the run has written no checkpoint yet, got step {step}")
    if step > last_checkpoint_step:
        raise InvalidArgument(field, f"step {step} is after the run's newest checkpoint (step {last_checkpoint_step})")


def _check_finite(field: str, value: float, minimum: float | None = None) -> None:
    if not math.isfinite(value) or (minimum is not None and value < minimum):
        bound = f" >= {minimum:g}" if minimum is not None else ""
        raise InvalidArgument(field, f"expected a finite number{bound}, got {value!r}")


def _check_result(field: str, r: EvalResult, last_checkpoint_step: int) -> None:
    """One reported result: its step a checkpoint of the run, every figure finite and of its kind."""
    _check_int(f"{field}.step", r.step, minimum=0, maximum=MAX_STEPS)
    _check_int(f"{field}.episodes", r.episodes, minimum=0, maximum=10**9)
    _check_finite(f"{field}.noise_sigma", r.noise_sigma, minimum=0.0)
    kind_name = f"EVAL_KIND_{r.kind.name}"
    if r.kind is EvalKind.NOISY and not r.noise_sigma > 0:
        raise InvalidArgument(f"{field}.noise_sigma", f"an {kind_name} result needs a sigma > 0, got {r.noise_sigma!r}")
    if r.kind is not EvalKind.NOISY and r.noise_sigma != 0:
        raise InvalidArgument(
            f"{field}.noise_sigma", f"applies to EVAL_KIND_NOISY only; {kind_name} needs 0, got {r.noise_sigma!r}"
        )
    allowed = _KIND_FIELDS[r.kind]
    for name in _RESULT_FIGURES:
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
            raise InvalidArgument(f"{field}.extra", f"expected names of 1..{MAX_NAME} characters, got {_short(key)}")
        _check_finite(f"{field}.extra[{key!r}]", value)
    if len(r.evaluator) > 256:
        raise InvalidArgument(f"{field}.evaluator", f"at most 256 characters, got {len(r.evaluator)}")
    _check_finite(f"{field}.duration_seconds", r.duration_seconds, minimum=0.0)
    _check_finite(f"{field}.finished_at", r.finished_at, minimum=0.0)
    _check_checkpoint_step(f"{field}.step", r.step, last_checkpoint_step)


def _check_int(field: str, value: object, minimum: int, maximum: int) -> None:
    """None passes (the default applies); otherwise an int within [minimum, maximum]."""
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidArgument(field, f"expected an integer, got {_short(value)}")
    if value < minimum or value > maximum:
        raise InvalidArgument(field, f"expected a value in [{minimum}, {maximum}], got {value}")


def _short(value: object, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"
