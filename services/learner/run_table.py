"""The learner's runs as its parts share them.

``RunTable`` holds the registry (every run, on disk), the runs with a training thread in this
process (``ActiveRun``: their stop events, watchers' queues and counters) under the one lock
every part takes, and the end of a run's events: ``settle`` closes them once the run has ended
and its final results are in (docs/service.md). It also turns a registry record into what a
client sees (``with_files``: no server paths).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

from services.learner.errors import InvalidArgument, NotFound, short
from services.learner.registry import RunRegistry
from services.learner.streams import Broadcaster, CheckpointSignal
from services.records import RunEvent, RunInfo, RunState
from services.telemetry.mcap_sink import segment_paths

log = logging.getLogger(__name__)

_RUN_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
# An absolute POSIX path of two or more parts; group 1 is its last part.
_ABSOLUTE_PATH = re.compile(r"(?<![\w.~<>:/-])/(?:[^\s'\"/:,()]+/)+([^\s'\"/:,()]*)")


class ActiveRun:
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


class RunTable:
    """The registry and the active runs, under ``lock`` (re-entrant: the parts nest it).

    ``root_dir`` holds ``registry.sqlite`` and ``runs/<run_id>/``. ``poll_s`` is how often a
    waiting stream looks again; ``closing`` is set last when the learner closes (streams end).
    """

    def __init__(
        self, root_dir: Path, data_dir: Path, registry: RunRegistry, poll_s: float, final_results_wait_s: float
    ) -> None:
        self.root_dir = root_dir
        self.data_dir = data_dir
        self.runs_dir = root_dir / "runs"
        self.registry = registry
        self.poll_s = poll_s
        self.final_results_wait_s = final_results_wait_s
        self.lock = threading.RLock()
        self.active: dict[str, ActiveRun] = {}
        self.closing = threading.Event()

    def run_dir(self, run_id: str) -> Path:
        return self.runs_dir / run_id

    def active_run(self, run_id: str) -> ActiveRun | None:
        with self.lock:
            return self.active.get(run_id)

    # ------------------------------------------------------------------------------- reads

    def get(self, run_id: str) -> RunInfo:
        """The run's registry record; InvalidArgument for a malformed id, NotFound for an unknown one."""
        if not isinstance(run_id, str) or not _RUN_ID.fullmatch(run_id):
            raise InvalidArgument("run_id", f"expected a run id (letters, digits, '.', '_', '-'), got {short(run_id)}")
        run = self.registry.get(run_id)
        if run is None:
            raise NotFound("run_id", f"no run {run_id!r}")
        return run

    def get_run(self, run_id: str) -> RunInfo:
        return self.with_files(self.get(run_id))

    def with_files(self, run: RunInfo) -> RunInfo:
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

    # -------------------------------------------------------------- a run's state and events

    def set_state(self, active: ActiveRun, state: RunState, error: str = "") -> None:
        """Record the run's new state, then show its record to its watchers."""
        self.registry.set_state(active.run_id, state, error)
        run = self.registry.get(active.run_id)
        if run is not None:
            active.events.publish(RunEvent(run=self.with_files(run)))

    def awaits_final_results(self, active: ActiveRun) -> bool:
        """Whether an ended run's watchers wait for its final checkpoint's results.

        The rule (docs/service.md): they wait when the run wrote a checkpoint, did not fail,
        an evaluator follows it (a StreamCheckpoints stream of the run is open, or one was sent
        the final checkpoint) and neither a result nor a skip is recorded for its final step.
        A run that evaluated in the learner recorded its final results before it ended, so it
        waits only when an evaluator also follows it and the learner did not evaluate that step
        (a stopped run). ``settle(force=True)`` ends the wait after ``final_results_wait_s``.
        """
        if active.reports_in_flight > 0:
            return True
        run = self.registry.get(active.run_id)
        if run is None or run.state is RunState.FAILED or run.last_checkpoint_step < 0:
            return False
        if active.checkpoint_streams <= 0 and not active.final_sent:
            return False
        return not self.registry.has_outcome(active.run_id, run.last_checkpoint_step)

    def settle(self, active: ActiveRun, force: bool = False) -> None:
        """Close an ended run's events (which ends its WatchRun streams) once its final results
        are in, or at once with ``force``; a no-op while it trains or after it was closed."""
        with self.lock:
            if active.settled or not active.done.is_set():
                return
            if not force and not self.closing.is_set() and self.awaits_final_results(active):
                active.waited = True
                return
            active.settled = True
            timer, active.settle_timer = active.settle_timer, None
        if timer is not None:  # its thread would otherwise sleep out final_results_wait_s
            timer.cancel()
        if active.waited:  # the run's record once more, with its final results
            run = self.registry.get(active.run_id)
            if run is not None:
                active.events.publish(RunEvent(run=self.with_files(run)))
            if force:
                log.info(
                    "run %s: no final results %.0f s after it ended; its watchers end",
                    active.run_id,
                    self.final_results_wait_s,
                )
        active.events.close()

    @contextlib.contextmanager
    def counted(
        self, active: ActiveRun | None, counter: Literal["checkpoint_streams", "reports_in_flight"]
    ) -> Iterator[None]:
        """Counts a call in ``active.<counter>`` while it runs: ``checkpoint_streams`` (an
        evaluator following the run) or ``reports_in_flight`` (a report recording results),
        both read by ``awaits_final_results``; when it ends, an ended run's watchers may stop
        waiting."""
        if active is None:
            yield
            return
        with self.lock:
            setattr(active, counter, getattr(active, counter) + 1)
        try:
            yield
        finally:
            with self.lock:
                setattr(active, counter, getattr(active, counter) - 1)
            self.settle(active)
