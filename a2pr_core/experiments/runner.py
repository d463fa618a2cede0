"""Run a suite's cells, resumably: a finished cell (``result.json`` present) is not run again,
an interrupted one resumes from its last checkpoint (the Trainer does that)."""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from a2pr_core.data.paths import atomic_path
from a2pr_core.experiments.suites import Cell, Profile, Suite

log = logging.getLogger(__name__)

MAZE_TRAJECTORY_EPISODES = 20


def git_commit(cwd: Path | None = None) -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=cwd or Path(__file__).resolve().parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def cell_dir(root: Path, suite: Suite, profile: Profile, cell: Cell) -> Path:
    return Path(root) / suite.name / profile.name / cell.key


def is_done(path: Path) -> bool:
    return (path / "result.json").is_file()


def _summary(evals: list[dict[str, Any]]) -> dict[str, Any]:
    scores = [(e["step"], e["metrics"]["normalized_score"]) for e in evals if e["kind"] == "returns"]
    values = [e for e in evals if e["kind"] == "value"]
    noisy = [e for e in evals if e["kind"] == "noisy"]
    out: dict[str, Any] = {}
    if scores:
        last10 = [s for _, s in scores[-10:]]
        out.update(final_score=scores[-1][1], final10_mean=float(np.mean(last10)),
                   best_score=max(s for _, s in scores), best_step=max(scores, key=lambda t: t[1])[0])
    if values:
        out.update(value_abs_error_mean=float(np.mean([v["metrics"]["value_abs_error_mean"] for v in values[-10:]])),
                   value_error_final=values[-1]["metrics"]["value_error_mean"])
    for sigma in sorted({e["noise_sigma"] for e in noisy}):
        last = [e["metrics"]["normalized_score"] for e in noisy if e["noise_sigma"] == sigma][-10:]
        out[f"noisy_final10_mean_sigma{sigma:g}"] = float(np.mean(last))
    return out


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
    return {"goals": goals, "returns": [r.episode_return for r in results],
            "trajectories": [list(r.trajectory) for r in results]}


def run_cell(cell: Cell, out: Path, data_dir: Path | None, record_trajectories: bool, progress: bool = False) -> dict[str, Any]:
    from a2pr_core.data import load_dataset
    from a2pr_core.training import Trainer

    cfg = cell.train_config()
    start = time.time()
    dataset = load_dataset(cfg.dataset_name, data_dir=data_dir, size=cell.profile.dataset_size)
    trainer = Trainer(cfg, dataset, out, progress=progress)
    result = trainer.run()
    evals = [json.loads(x) for x in (out / "evals.jsonl").read_text().splitlines() if x.strip()]
    summary = {
        "suite": cell.suite, "arm": cell.arm.label, "algo": cell.arm.algo, "task": cell.task,
        "seed": cell.seed, "steps": result.final_step, "profile": cell.profile.name,
        "overrides": dict(cell.arm.overrides), "dataset_size": len(dataset),
        "wall_seconds": time.time() - start, "commit": git_commit(), **_summary(evals),
    }
    if record_trajectories and result.checkpoint is not None:
        traj = maze_trajectories(result.checkpoint, cell.seed)
        (out / "trajectories.json").write_text(json.dumps(traj))
        summary["goal_shares"] = {str(g): traj["goals"].count(g) / len(traj["goals"]) for g in (-1, 0, 1, 2)}
    with atomic_path(out / "result.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2))
    return summary


def _run_cell_job(args: tuple[dict[str, Any], str, str | None, bool]) -> dict[str, Any]:
    cell_dict, out, data_dir, record = args
    from a2pr_core.experiments.suites import Arm, Cell, Profile
    from a2pr_core.threads import configure_threads

    configure_threads(1)
    arm = Arm(**{**cell_dict["arm"], "overrides": tuple(tuple(x) for x in cell_dict["arm"]["overrides"])})
    cell = Cell(cell_dict["suite"], arm, cell_dict["task"], cell_dict["seed"], cell_dict["steps"],
                Profile(**{**cell_dict["profile"], "seeds": tuple(cell_dict["profile"]["seeds"])}),
                tuple(cell_dict["noise_sigmas"]))
    return run_cell(cell, Path(out), Path(data_dir) if data_dir else None, record)


def run_suite(
    suite: Suite,
    profile: Profile,
    root: Path,
    data_dir: Path | None = None,
    jobs: int = 1,
    on_done: Callable[[Cell, dict[str, Any]], None] | None = None,
    cells: Sequence[Cell] | None = None,
) -> list[dict[str, Any]]:
    """Run every unfinished cell (``jobs`` processes, one torch thread each) and return all results."""
    from a2pr_core.data import load_dataset

    cells = list(cells if cells is not None else suite.cells(profile))
    todo = [c for c in cells if not is_done(cell_dir(root, suite, profile, c))]
    # Make each dataset once, before any worker needs it.
    for task in sorted({c.task for c in todo}):
        load_dataset(task, data_dir=data_dir, size=profile.dataset_size)
    log.info("suite %s (%s): %d cells, %d to run", suite.name, profile.name, len(cells), len(todo))
    if jobs <= 1:
        for c in todo:
            res = run_cell(c, cell_dir(root, suite, profile, c), data_dir, suite.record_trajectories)
            if on_done:
                on_done(c, res)
    else:
        args = [(asdict(c), str(cell_dir(root, suite, profile, c)), str(data_dir) if data_dir else None,
                 suite.record_trajectories) for c in todo]
        with mp.get_context("spawn").Pool(jobs) as pool:
            for c, res in zip(todo, pool.imap(_run_cell_job, args)):
                if on_done:
                    on_done(c, res)
    return [json.loads((cell_dir(root, suite, profile, c) / "result.json").read_text())
            for c in cells if is_done(cell_dir(root, suite, profile, c))]
