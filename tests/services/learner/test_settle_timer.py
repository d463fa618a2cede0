"""A run an evaluator follows waits for its final results on a timer; the report that settles
it first ends the timer's thread at once (found by the soak: one thread per run, each asleep
for ``final_results_wait_s``, 300 s, so a learner going through a run every 2 s held ~150).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

from a2pr_core.checkpoint import checkpoint_path
from services.learner.client import LearnerClient
from services.learner.server import serve
from tests.security.hostile import InstantTrainer


class FinalCheckpointTrainer(InstantTrainer):
    """Writes a (dummy) final checkpoint file, reports it, gives a follower a moment, ends."""

    def __init__(self, cfg: Any, dataset: Any, out_dir: Path, callbacks: Any = (), evaluate: bool = False) -> None:
        super().__init__(cfg, dataset, out_dir, callbacks, evaluate)
        self.out_dir, self.callbacks = Path(out_dir), list(callbacks)

    def run(self, stop_event: threading.Event | None = None) -> Any:
        path = checkpoint_path(self.out_dir / "checkpoints", self.cfg.steps)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"not a real checkpoint: streamed as bytes")
        for cb in self.callbacks:
            cb.on_checkpoint(self.cfg.steps, path)
        time.sleep(1.0)  # the follower receives the final checkpoint
        return super().run(stop_event)


def _timers() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if isinstance(t, threading.Timer) and t.is_alive()]


def test_the_report_that_settles_a_run_ends_its_final_results_timer(tmp_path: Path, data_dir: Path) -> None:
    server = serve(port=0, root_dir=tmp_path / "root", metrics_port=None, data_dir=data_dir,
                   trainer_factory=FinalCheckpointTrainer)  # fmt: skip
    try:
        before = set(_timers())
        with LearnerClient(server.address) as client:
            run = client.start("td3bc", "hopper-random", 10, dataset="tiny-hopper.hdf5")
            blobs = list(client.stream_checkpoints(run.run_id))  # ends when the run has ended
            assert [b.final for b in blobs] == [True]
            while not client.get(run.run_id).state.ended:
                time.sleep(0.05)
            waiting = set(_timers()) - before
            assert len(waiting) == 1, waiting  # the run waits for its final results
            client.report(run.run_id, skipped_steps=[10])  # an outcome for the final checkpoint
            deadline = time.monotonic() + 5
            while any(t.is_alive() for t in waiting) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert not any(t.is_alive() for t in waiting), "the timer sleeps on after the run settled"
    finally:
        server.stop()
