"""The learner's server streams: WatchRun (a run's events) and StreamCheckpoints (its files).

Each open stream holds a server thread, so they are counted against ``max_streams``; a
stream waits on its run's broadcaster or checkpoint signal, looking again every
``RunTable.poll_s`` and at once when its caller goes away (``on_end``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import threading
from collections.abc import Callable, Iterator

from a2pr_core.checkpoint import list_checkpoints
from services.learner.errors import ResourceExhausted, check_int
from services.learner.run_table import ActiveRun, RunTable
from services.learner.streams import checkpoint_chunks
from services.records import CheckpointChunk, RunEvent
from services.telemetry.prometheus_sink import LearnerMetrics

log = logging.getLogger(__name__)

# Registers a function to call when a stream's caller goes away (gRPC: ``context.add_callback``).
OnEnd = Callable[[Callable[[], None]], object] | None


class RunStreams:
    """WatchRun and StreamCheckpoints over the runs of ``table``."""

    def __init__(
        self, table: RunTable, metrics: LearnerMetrics | None, max_streams: int, chunk_size: int, max_steps: int
    ) -> None:
        self.table = table
        self.metrics = metrics
        self.max_streams = max_streams
        self.chunk_size = chunk_size
        self.max_steps = max_steps
        self._open = 0
        self._lock = threading.Lock()

    @contextlib.contextmanager
    def _slot(self) -> Iterator[None]:
        """Each open stream holds a server thread; past ``max_streams`` new streams are refused
        so that unary calls always find a thread."""
        with self._lock:
            if self._open >= self.max_streams:
                raise ResourceExhausted(
                    "streams", f"{self._open} streams are open, the learner's limit is {self.max_streams}"
                )
            self._open += 1
        if self.metrics is not None:
            self.metrics.watchers.inc()
        try:
            yield
        finally:
            with self._lock:
                self._open -= 1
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
        self.table.get(run_id)
        active = self.table.active_run(run_id)
        with self._slot():
            yield from self._watch(run_id, active, include_history, is_active, on_end)

    def _watch(
        self,
        run_id: str,
        active: ActiveRun | None,
        include_history: bool,
        is_active: Callable[[], bool],
        on_end: OnEnd,
    ) -> Iterator[RunEvent]:
        table = self.table
        sub = active.events.subscribe() if active is not None else None
        if sub is not None and on_end is not None:
            on_end(sub.wake)
        try:
            yield RunEvent(run=table.get_run(run_id))
            if include_history:
                for result in table.registry.evaluations(run_id):
                    yield RunEvent(evaluation=result)
            if sub is None:
                return
            while is_active() and not table.closing.is_set():
                events, dropped, closed = sub.get(table.poll_s)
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
        table = self.table
        run = table.get(run_id)
        check_int("from_step", from_step, minimum=0, maximum=self.max_steps)
        ckpt_dir = table.run_dir(run_id) / "checkpoints"
        active = table.active_run(run_id)
        if active is not None and on_end is not None:
            on_end(active.checkpoints.notify)  # a spurious wake only re-reads the directory
        sent_up_to = from_step - 1
        generation = -1
        with self._slot(), table.counted(active, "checkpoint_streams"):
            while is_active() and not table.closing.is_set():
                ended = active is None or active.done.is_set()
                if active is not None:
                    generation = active.checkpoints.generation
                if active is not None and active.stop_requested and not ended:
                    # Stopping: its newest checkpoint is the final one once the run has ended.
                    active.checkpoints.wait(generation, table.poll_s)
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
                active.checkpoints.wait(generation, table.poll_s)
