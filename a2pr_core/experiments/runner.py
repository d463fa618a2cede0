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


_CODE_COMMIT: str | None = None


def code_commit() -> str:
    """The commit of the code this process runs: read once, when the process's first cell
    starts (a later read would name whatever the checkout moved to meanwhile)."""
    global _CODE_COMMIT
    if _CODE_COMMIT is None:
        _CODE_COMMIT = git_commit()
    return _CODE_COMMIT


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


def _finish_cell(cell: Cell, out: Path, result: Any, dataset_size: int, start: float, record_trajectories: bool) -> dict[str, Any]:
    """Summarize a trained cell into ``result.json`` (written last: its presence marks the cell done)."""
    evals = [json.loads(x) for x in (out / "evals.jsonl").read_text().splitlines() if x.strip()]
    summary = {
        "suite": cell.suite, "arm": cell.arm.label, "algo": cell.arm.algo, "task": cell.task,
        "seed": cell.seed, "steps": result.final_step, "profile": cell.profile.name,
        "overrides": dict(cell.arm.overrides), "dataset_size": dataset_size,
        "wall_seconds": time.time() - start, "commit": code_commit(), **_summary(evals),
    }
    if record_trajectories and result.checkpoint is not None:
        traj = maze_trajectories(result.checkpoint, cell.seed)
        (out / "trajectories.json").write_text(json.dumps(traj))
        summary["goal_shares"] = {str(g): traj["goals"].count(g) / len(traj["goals"]) for g in (-1, 0, 1, 2)}
    with atomic_path(out / "result.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2))
    return summary


def run_cell(cell: Cell, out: Path, data_dir: Path | None, record_trajectories: bool, progress: bool = False) -> dict[str, Any]:
    from a2pr_core.data import load_dataset
    from a2pr_core.training import Trainer

    code_commit()
    cfg = cell.train_config()
    start = time.time()
    dataset = load_dataset(cfg.dataset_name, data_dir=data_dir, size=cell.profile.dataset_size)
    result = Trainer(cfg, dataset, out, progress=progress).run()
    return _finish_cell(cell, out, result, len(dataset), start, record_trajectories)


def run_stacked(cells: Sequence[Cell], outs: Sequence[Path], data_dir: Path | None, record_trajectories: bool) -> list[dict[str, Any]]:
    """Cells that differ only in their seed, trained together (``MultiSeedTrainer``: stacked
    parameters, each seed exactly its single-seed run up to float rounding). Seeds that would
    resume from different steps are run one at a time instead."""
    from a2pr_core.data import load_dataset
    from a2pr_core.multiseed import MultiSeedTrainer

    code_commit()
    cfg = cells[0].train_config()
    start = time.time()
    dataset = load_dataset(cfg.dataset_name, data_dir=data_dir, size=cells[0].profile.dataset_size)
    try:
        trainer = MultiSeedTrainer(cfg, [c.seed for c in cells], dataset, list(outs))
    except ValueError as exc:  # different resume points
        log.info("%s: %s; running the seeds one at a time", cells[0].key, exc)
        return [run_cell(c, o, data_dir, record_trajectories) for c, o in zip(cells, outs)]
    results = trainer.run()
    return [_finish_cell(c, o, r, len(dataset), start, record_trajectories) for c, o, r in zip(cells, outs, results)]


def seed_groups(cells: Sequence[Cell]) -> list[list[Cell]]:
    """Cells grouped by everything but the seed (arm, task, steps), in first-seen order."""
    groups: dict[tuple[Any, ...], list[Cell]] = {}
    for c in cells:
        groups.setdefault((c.arm, c.task, c.steps, c.noise_sigmas), []).append(c)
    return list(groups.values())


def _cell_from_dict(d: dict[str, Any]) -> Cell:
    from a2pr_core.experiments.suites import Arm

    arm = Arm(**{**d["arm"], "overrides": tuple(tuple(x) for x in d["arm"]["overrides"])})
    return Cell(d["suite"], arm, d["task"], d["seed"], d["steps"],
                Profile(**{**d["profile"], "seeds": tuple(d["profile"]["seeds"])}), tuple(d["noise_sigmas"]))


def _run_job(args: tuple[list[dict[str, Any]], list[str], str | None, bool]) -> list[dict[str, Any]]:
    """A worker process's job: one cell, or a group of seeds trained stacked."""
    cell_dicts, outs, data_dir, record = args
    from a2pr_core.threads import configure_threads

    configure_threads(1)
    cells = [_cell_from_dict(d) for d in cell_dicts]
    data = Path(data_dir) if data_dir else None
    if len(cells) == 1:
        return [run_cell(cells[0], Path(outs[0]), data, record)]
    return run_stacked(cells, [Path(o) for o in outs], data, record)


def run_suite(
    suite: Suite,
    profile: Profile,
    root: Path,
    data_dir: Path | None = None,
    jobs: int = 1,
    on_done: Callable[[Cell, dict[str, Any]], None] | None = None,
    cells: Sequence[Cell] | None = None,
    stack_seeds: bool = False,
) -> list[dict[str, Any]]:
    """Run every unfinished cell (``jobs`` processes, one torch thread each) and return all
    results. ``stack_seeds``: the unfinished seeds of each arm x task train together in one
    process (``MultiSeedTrainer``)."""
    from a2pr_core.data import load_dataset

    cells = list(cells if cells is not None else suite.cells(profile))
    todo = [c for c in cells if not is_done(cell_dir(root, suite, profile, c))]
    # Make each dataset once, before any worker needs it.
    for task in sorted({c.task for c in todo}):
        load_dataset(task, data_dir=data_dir, size=profile.dataset_size)
    log.info("suite %s (%s): %d cells, %d to run%s", suite.name, profile.name, len(cells), len(todo),
             " (seeds stacked)" if stack_seeds else "")
    units = seed_groups(todo) if stack_seeds else [[c] for c in todo]
    if jobs <= 1:
        for unit in units:
            outs = [cell_dir(root, suite, profile, c) for c in unit]
            if len(unit) == 1:
                done = [run_cell(unit[0], outs[0], data_dir, suite.record_trajectories)]
            else:
                done = run_stacked(unit, outs, data_dir, suite.record_trajectories)
            for c, res in zip(unit, done):
                if on_done:
                    on_done(c, res)
    else:
        args = [([asdict(c) for c in unit], [str(cell_dir(root, suite, profile, c)) for c in unit],
                 str(data_dir) if data_dir else None, suite.record_trajectories) for unit in units]
        with mp.get_context("spawn").Pool(jobs) as pool:
            for unit, done in zip(units, pool.imap(_run_job, args)):
                for c, res in zip(unit, done):
                    if on_done:
                        on_done(c, res)
    return [json.loads((cell_dir(root, suite, profile, c) / "result.json").read_text())
            for c in cells if is_done(cell_dir(root, suite, profile, c))]
