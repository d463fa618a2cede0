"""A resumed run's reported step never goes backwards, through the real gRPC API.

A learner is killed (SIGKILL) some steps past a run's newest checkpoint; the restarted learner
trains those steps again from the checkpoint. GetRun, ListRuns and WatchRun (its Run snapshots
and progress events) must show the furthest step reached, never the replayed ones below it.
"""

from __future__ import annotations

import signal
import threading
import time

from services.learner.client import LearnerClient
from tests.reliability.procs import ALGO, DATASET, FAST, TASK

CKPT_EVERY = 100
STEPS = 400


def test_a_resumed_runs_step_never_decreases_in_get_list_and_watch(learner_proc, tmp_path) -> None:
    root = tmp_path / "root"
    learner = learner_proc(root)
    with LearnerClient(learner.address) as client:
        run = client.start(
            ALGO, TASK, STEPS, dataset=DATASET, overrides=FAST, seed=1, checkpoint_every=CKPT_EVERY, log_every=10
        )
        checkpoint = -1
        for event in client.watch(run.run_id):
            if event.checkpoint is not None:
                checkpoint = event.checkpoint.step
            if checkpoint > 0 and event.progress is not None and event.progress.step >= checkpoint + 60:
                break
        reached = client.get(run.run_id).step  # what a dashboard showed last
        learner.kill(signal.SIGKILL)
    learner.wait(10)
    assert reached >= checkpoint + 60

    learner = learner_proc(root)
    seen: list[tuple[str, int]] = []
    done = threading.Event()
    with LearnerClient(learner.address) as client:

        def watch() -> None:
            for event in client.watch(run.run_id):
                if event.run is not None:
                    seen.append(("WatchRun.run", event.run.step))
                if event.progress is not None:
                    seen.append(("WatchRun.progress", event.progress.step))
            done.set()

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        deadline = time.monotonic() + 180
        while not done.is_set() and time.monotonic() < deadline:
            got = client.get(run.run_id)
            seen.append(("GetRun", got.step))
            listed = {r.run_id: r.step for r in client.list()}
            seen.append(("ListRuns", listed[run.run_id]))
            if got.state.ended:
                break
            time.sleep(0.05)
        watcher.join(60)
        final = client.get(run.run_id)
    assert final.step == STEPS, final
    for source in ("GetRun", "ListRuns", "WatchRun.run", "WatchRun.progress"):
        steps = [s for name, s in seen if name == source]
        assert steps, source
        assert all(s >= reached for s in steps), (source, reached, steps[:20])
        assert steps == sorted(steps), (source, steps)
