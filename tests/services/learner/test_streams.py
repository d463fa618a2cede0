"""Bounded watcher queues, checkpoint chunking and the client's reassembly."""

from __future__ import annotations

import dataclasses
import hashlib
import threading
from pathlib import Path

import pytest

from services.learner.client import CheckpointStreamError, reassemble_checkpoints
from services.learner.streams import Broadcaster, CheckpointSignal, checkpoint_chunks
from services.records import RunEvent, TrainingProgress


def _progress(step: int) -> RunEvent:
    return RunEvent(progress=TrainingProgress(step=step, total_steps=100, steps_per_second=1.0))


def test_a_full_queue_drops_the_oldest_and_counts_them() -> None:
    hub = Broadcaster(maxlen=3)
    sub = hub.subscribe()
    for step in range(1, 6):
        hub.publish(_progress(step))  # never blocks, whatever the reader does
    events, dropped, closed = sub.get(timeout=0)
    assert [e.progress.step for e in events] == [3, 4, 5] and dropped == 2 and not closed
    hub.publish(_progress(6))
    hub.close()
    events, dropped, closed = sub.get(timeout=0)
    assert [e.progress.step for e in events] == [6] and dropped == 0 and not closed  # drained first
    assert sub.get(timeout=0) == ([], 0, True)
    late = hub.subscribe()
    assert late.get(timeout=0) == ([], 0, True)


def test_checkpoint_signal_never_misses_a_notify_between_look_and_wait() -> None:
    signal = CheckpointSignal()
    seen = signal.generation
    signal.notify()  # happens while the stream is busy
    assert signal.wait(seen, timeout=5.0) == seen + 1  # returns at once
    woke = threading.Event()
    t = threading.Thread(target=lambda: (signal.wait(signal.generation, 5.0), woke.set()))
    t.start()
    signal.notify()
    t.join(5)
    assert woke.is_set()


def test_chunks_reassemble_to_the_file_and_damage_is_detected(tmp_path: Path) -> None:
    data = bytes(range(256)) * 41  # 10,496 bytes
    path = tmp_path / "step_00000007.a2pr"
    path.write_bytes(data)
    chunks = list(checkpoint_chunks(path, 7, skipped_steps=(5,), final=True, chunk_size=4096))
    assert [len(c.data) for c in chunks] == [4096, 4096, 2304]
    assert chunks[0].info is not None and chunks[0].info.size_bytes == len(data) and chunks[0].skipped_steps == (5,)
    assert [c.last for c in chunks] == [False, False, True] and chunks[-1].sha256 == hashlib.sha256(data).hexdigest()
    (blob,) = reassemble_checkpoints(chunks)
    assert blob.data == data and blob.step == 7 and blob.final and blob.skipped_steps == (5,)
    assert [b.step for b in reassemble_checkpoints(chunks + chunks)] == [7, 7]
    with pytest.raises(CheckpointStreamError):
        list(reassemble_checkpoints([chunks[0], chunks[2]]))
    with pytest.raises(CheckpointStreamError):
        list(reassemble_checkpoints([*chunks[:2], dataclasses.replace(chunks[2], data=b"x" * 2304)]))


def test_an_empty_file_is_one_last_chunk(tmp_path: Path) -> None:
    path = tmp_path / "empty.a2pr"
    path.write_bytes(b"")
    (chunk,) = checkpoint_chunks(path, 0)
    assert chunk.last and chunk.data == b"" and chunk.total_size == 0


def test_streams_past_the_limit_are_refused_and_slots_come_back(tmp_path: Path, data_dir: Path) -> None:
    from services.learner.handler import LearnerHandler, ResourceExhausted
    from services.records import TrainingSpec

    handler = LearnerHandler(tmp_path / "root", data_dir=data_dir, max_streams=1)
    try:
        handler.registry.create_run("r1", TrainingSpec(algorithm="a2pr", task="hopper-random", steps=10), {}, {}, 10)
        first = handler.watch_run("r1")
        assert next(first).run is not None  # holds the only slot while suspended
        with pytest.raises(ResourceExhausted, match="^streams: "):
            next(handler.stream_checkpoints("r1"))
        first.close()
        assert [e.run.run_id for e in handler.watch_run("r1") if e.run] == ["r1"]
    finally:
        handler.close()
