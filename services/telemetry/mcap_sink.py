"""MCAP telemetry: one file per run (per learner session: a resumed run starts a new segment).

Messages are the project's own protobuf records (``proto/a2pr/v1/telemetry.proto``), with
their schemas registered under their full names by mcap-protobuf-support, so Foxglove and
the ``mcap`` reader decode them without a2pr installed. Topics: ``/run/config``,
``/train/metrics``, ``/checkpoints``, ``/eval/returns``, ``/eval/value``, ``/eval/noisy``.
The file is chunked (zstd). Every message is in the file (a finished chunk, flushed to the OS)
within ``flush_seconds`` (default 2 s) of being written, by a timer, whatever comes next; a
checkpoint and an evaluation result are flushed at once. So a learner killed with SIGKILL
loses at most the last ``flush_seconds`` of training metrics and no result, and a live file
can be read while it is written: ``services.telemetry.export.read_messages`` (and
``a2pr runs export``) read it record by record and stop cleanly at its unfinished end.
``close`` writes the summary and footer.

A write the disk refuses (full, or an I/O error) is logged once, as one line naming the file,
and ends the segment there: the records flushed before it stay readable, later ones of this
session are dropped, and ``close`` only releases the file (no traceback at shutdown).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from mcap_protobuf.writer import Writer

from services import serde
from services.records import CheckpointInfo, EvalKind, EvalResult, RunInfo, TrainingProgress

TOPIC_CONFIG = "/run/config"
TOPIC_METRICS = "/train/metrics"
TOPIC_CHECKPOINTS = "/checkpoints"
EVAL_TOPICS: dict[EvalKind, str] = {
    EvalKind.RETURNS: "/eval/returns",
    EvalKind.VALUE: "/eval/value",
    EvalKind.NOISY: "/eval/noisy",
}
SEGMENT_PATTERN = "telemetry-*.mcap"

log = logging.getLogger(__name__)


def segment_paths(run_dir: Path) -> list[Path]:
    """A run's MCAP segments in the order they were written."""
    return sorted(Path(run_dir).glob(SEGMENT_PATTERN))


def next_segment_path(run_dir: Path) -> Path:
    existing = segment_paths(run_dir)
    index = int(existing[-1].stem.split("-")[-1]) + 1 if existing else 0
    return Path(run_dir) / f"telemetry-{index:03d}.mcap"


class McapSink:
    """Writes one run's telemetry to ``run_dir/telemetry-NNN.mcap`` (a new segment per session)."""

    def __init__(
        self,
        run_dir: Path,
        run: RunInfo,
        chunk_size: int = 256 * 1024,
        flush_seconds: float = 2.0,
    ) -> None:
        self.path = next_segment_path(run_dir)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # closed in close()
        self._writer = Writer(self._file, chunk_size=chunk_size)
        self._writer.add_metadata("a2pr.run", {"run_id": run.run_id, "segment": self.path.name})
        self._lock = threading.Lock()
        self._flush_seconds = flush_seconds
        self._dirty = False
        self._closed = False
        self._failed = False  # the disk refused a write: the segment ends at its last flush
        self._stop = threading.Event()
        self._write(TOPIC_CONFIG, serde.run_config_to_proto(run), time.time())
        self._flush()
        self._timer = threading.Thread(target=self._flush_on_timer, name=f"a2pr-mcap-{run.run_id}", daemon=True)
        self._timer.start()

    def _flush_on_timer(self) -> None:
        while not self._stop.wait(self._flush_seconds):
            self._flush()

    def _write(self, topic: str, message: object, at: float) -> None:
        ns = int(at * 1e9)
        with self._lock:
            if self._closed or self._failed:
                return
            try:
                self._writer.write_message(topic, message, log_time=ns, publish_time=ns)
            except OSError as exc:
                self._fail(exc)
                return
            self._dirty = True

    def _flush(self) -> None:
        with self._lock:
            if not self._closed and not self._failed and self._dirty:
                try:
                    self._writer._writer.flush()  # finishes the open chunk and flushes the file
                except OSError as exc:
                    self._fail(exc)
                    return
                self._dirty = False

    def _fail(self, exc: OSError) -> None:
        """The disk refused a write (under the lock): say so once and write no more."""
        self._failed = True
        log.warning("MCAP %s: %s; the segment ends at its last flush", self.path, exc.strerror or exc)

    def on_metrics(self, progress: TrainingProgress) -> None:
        self._write(TOPIC_METRICS, serde.training_progress_to_proto(progress), progress.time)

    def on_checkpoint(self, info: CheckpointInfo) -> None:
        self._write(TOPIC_CHECKPOINTS, serde.checkpoint_info_to_proto(info), info.written_at)
        self._flush()

    def on_eval(self, result: EvalResult) -> None:
        self._write(EVAL_TOPICS[result.kind], serde.eval_result_to_proto(result), result.finished_at or time.time())
        self._flush()

    def on_skipped(self, steps: Sequence[int]) -> None:
        pass  # recorded in the registry; the MCAP file holds what was evaluated

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if not self._failed:
                try:
                    self._writer.finish()
                except OSError as exc:
                    self._fail(exc)
            try:
                self._file.close()
            except OSError as exc:  # the buffered tail cannot be written either; the fd is closed
                if not self._failed:
                    self._fail(exc)
        if self._timer is not threading.current_thread():
            self._timer.join(timeout=5.0)
