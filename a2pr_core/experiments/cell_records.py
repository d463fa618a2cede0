"""What a cell records beside its training run: the clock of its processes (wall and CPU
time across resumes, the commit each ran) and, on the maze, the trajectories of the policy at
the log steps of the last part of training (``TRAJECTORY_FRACTION``).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from a2pr_core.data.paths import atomic_path
from a2pr_core.experiments.suites import Cell
from a2pr_core.training import TrainingCallbacksBase

log = logging.getLogger(__name__)


MAZE_TRAJECTORY_EPISODES = 20


TRAJECTORY_FRACTION = 0.1
"""Maze trajectories are recorded at every log step of the last 10% of training."""


def trajectory_steps(steps: int, log_every: int | None = None) -> list[int]:
    """The log steps in the last ``TRAJECTORY_FRACTION`` of training (the final step included),
    at which a maze run records its policy's trajectories."""
    every = log_every or min(1000, steps)
    start = steps * (1 - TRAJECTORY_FRACTION)
    points = [s for s in range(every, steps + 1, every) if s > start]
    return sorted(set(points) | {steps})


class CellClock(TrainingCallbacksBase):
    """The cell's wall and CPU time across resumes: ``elapsed.json`` holds the seconds trained
    up to the last log step or checkpoint, and a resumed run adds to them (time after that, lost in a
    crash, is not counted). Wall time x threads is the core-hours a cell held; CPU time is what
    it used (less than the wall time when the core was shared with other work). A cell resumed
    from an ``elapsed.json`` without CPU seconds (written before they were kept) has none."""

    def __init__(self, out: Path) -> None:
        self.path = Path(out) / "elapsed.json"
        prior = json.loads(self.path.read_text()) if self.path.is_file() else {}
        self.prior = float(prior.get("seconds", 0.0))
        cpu = prior.get("cpu_seconds", None if prior else 0.0)
        self.prior_cpu = None if cpu is None else float(cpu)
        # Each process that trained the cell: the step it started from and its code's commit (a
        # cell resumed under other code says so). Time recorded before runs were kept: one run
        # from step 0 whose commit is unknown.
        self.prior_runs: list[dict[str, Any]] = list(
            prior.get("runs", [{"from_step": 0, "commit": None}] if prior else [])
        )
        self.runs: list[dict[str, Any]] = list(self.prior_runs)
        self.start = time.time()
        self.start_cpu = time.process_time()
        self.last_step = int(prior.get("step", 0))

    def begin(self, step: int, commit: str) -> None:
        """This process trains from ``step`` (its resume point): earlier runs that started at or
        after it trained nothing that was kept (their steps are trained again) and are dropped."""
        if step > 0 and not self.path.is_file():  # a checkpoint without its time: CPU time unknown
            self.prior_cpu = None
        self.runs = [r for r in self.prior_runs if int(r["from_step"]) < step]
        if step > 0 and (not self.runs or int(self.runs[0]["from_step"]) > 0):
            # a checkpoint from a process that wrote no runs (stopped before its first log step,
            # or older code): its steps were trained by an unrecorded commit
            self.runs.insert(0, {"from_step": 0, "commit": None})
        self.runs.append({"from_step": int(step), "commit": commit})
        self.last_step = int(step)
        self._write()

    def seconds(self) -> float:
        return self.prior + time.time() - self.start

    def cpu_seconds(self) -> float | None:
        """Process CPU time (every thread) over all resumes; None when a resume lost it."""
        if self.prior_cpu is None:
            return None
        return self.prior_cpu + time.process_time() - self.start_cpu

    def on_metrics(self, step: int, metrics: dict[str, float]) -> None:
        self.last_step = step
        self._write()

    def on_checkpoint(self, step: int, path: Path) -> None:
        # A stop checkpoints between log steps: the time up to it is the cell's too.
        self.last_step = step
        self._write()

    def _write(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(self.path) as tmp:
            tmp.write_text(
                json.dumps(
                    {
                        "seconds": self.seconds(),
                        "cpu_seconds": self.cpu_seconds(),
                        "step": self.last_step,
                        "runs": self.runs,
                    }
                )
            )


class TrajectoryRecorder(TrainingCallbacksBase):
    """Maze: at every step of ``trajectory_steps``, the current policy's episodes with their
    (x, y) paths, appended to ``trajectories_train.jsonl`` (a resumed run records its steps
    again; the last record of a step counts)."""

    def __init__(self, out: Path, cell: Cell, episodes: int) -> None:
        cfg = cell.train_config()
        self.path = Path(out) / "trajectories_train.jsonl"
        self.steps = set(trajectory_steps(cell.steps, cfg.log_every))
        self.episodes = episodes
        self.seed = cell.seed
        self.trainer: Any = None

    def on_metrics(self, step: int, metrics: dict[str, float]) -> None:
        if step not in self.steps or self.trainer is None:
            return
        from a2pr_core.envs.maze import DEFAULT_GOAL_REWARDS
        from a2pr_core.evaluation import run_episodes

        results = run_episodes(
            self.trainer.policy(), self.trainer.env_id, range(self.episodes), self.seed, record_xy=True
        )
        goals = []
        for r in results:
            hit = [i for i, g in enumerate(DEFAULT_GOAL_REWARDS) if abs(r.episode_return - g) < 1e-6]
            goals.append(hit[0] if hit else -1)
        rec = {
            "step": step,
            "goals": goals,
            "returns": [r.episode_return for r in results],
            "trajectories": [np.asarray(r.trajectory).round(4).tolist() for r in results],
        }
        with self.path.open("a") as fh:
            fh.write(json.dumps(rec) + "\n")


def collect_trajectories(out: Path, final_step: int) -> dict[str, Any]:
    """The recorded last-10% trajectories of a run, one record per step (the last written)."""
    by_step: dict[int, dict[str, Any]] = {}
    path = Path(out) / "trajectories_train.jsonl"
    for line in path.read_text().splitlines() if path.is_file() else []:
        try:
            rec = json.loads(line)
        except ValueError:
            continue  # a torn last line from a crash
        if rec["step"] <= final_step:
            by_step[rec["step"]] = rec
    steps = sorted(by_step)
    return {
        "steps": [s for s in steps for _ in by_step[s]["goals"]],
        "goals": [g for s in steps for g in by_step[s]["goals"]],
        "returns": [x for s in steps for x in by_step[s]["returns"]],
        "trajectories": [t for s in steps for t in by_step[s]["trajectories"]],
    }


def maze_trajectories(checkpoint: Path, seed: int, episodes: int = MAZE_TRAJECTORY_EPISODES) -> dict[str, Any]:
    """Final-evaluation episodes of a maze policy with their (x, y) paths and the goal reached."""
    from a2pr_core.checkpoint import load_checkpoint
    from a2pr_core.envs.maze import DEFAULT_GOAL_REWARDS
    from a2pr_core.evaluation import run_episodes

    ckpt = load_checkpoint(checkpoint)
    results = run_episodes(ckpt.policy, ckpt.env_id, range(episodes), seed, record_xy=True)
    goals = []
    for r in results:
        hit = [i for i, g in enumerate(DEFAULT_GOAL_REWARDS) if abs(r.episode_return - g) < 1e-6]
        goals.append(hit[0] if hit else -1)
    return {
        "goals": goals,
        "returns": [r.episode_return for r in results],
        "trajectories": [list(r.trajectory) for r in results],
    }
