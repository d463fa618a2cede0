"""What the suite report reads: the cells of the results tree, their scores and aggregates,
the maze runs' goals and the maze datasets' start actions.

Table cells are the normalized score's mean and standard error over the final 10 evaluations
and all seeds (the paper's main table); the best evaluation is a separate column. Aggregates
over tasks x seeds use rliable's stratified bootstrap (95% intervals for mean, median, IQM and
optimality gap). The tables (report_tables), figures (report_figures) and verdicts
(report_claims) are computed from these; report.py writes RESULTS.md.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from a2pr_core.experiments.suites import Profile, Suite
from a2pr_core.extras import require

if TYPE_CHECKING:
    from a2pr_core.data import Dataset


def load_results(root: Path, suite: Suite, profile: Profile) -> list[dict[str, Any]]:
    """Every published cell of ``suite`` under the results tree ``root``
    (``<profile>/<suite>/<arm>/<task>/seed_<n>/``, results_tree.result_dir)."""
    base = Path(root) / profile.name / suite.name
    out = []
    for res in sorted(base.glob("*/*/seed_*/result.json")):
        rec = json.loads(res.read_text())
        rec["_dir"] = str(res.parent)
        rec["_evals"] = [json.loads(x) for x in (res.parent / "evals.jsonl").read_text().splitlines() if x.strip()]
        out.append(rec)
    return out


def final10(rec: dict[str, Any], kind: str = "returns", sigma: float | None = None) -> list[float]:
    """The normalized scores of the cell's last 10 evaluations of ``kind`` (``sigma``: at that
    noise level only)."""
    vals = [
        e["metrics"]["normalized_score"]
        for e in rec["_evals"]
        if e["kind"] == kind and (sigma is None or e["noise_sigma"] == sigma)
    ]
    return vals[-10:]


def mean_se(values: Sequence[float]) -> tuple[float, float]:
    v = np.asarray(values, dtype=float)
    if len(v) == 0:
        return math.nan, math.nan
    se = float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else 0.0
    return float(v.mean()), se


def score_table(
    results: list[dict[str, Any]], kind: str = "returns", sigma: float | None = None
) -> dict[tuple[str, str], dict[str, float]]:
    """(task, arm) -> mean, se over final-10 evaluations x seeds, best evaluation, seeds."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in results:
        groups[(r["task"], r["arm"])].append(r)
    table = {}
    for key, recs in groups.items():
        pooled = [x for r in recs for x in final10(r, kind, sigma)]
        m, se = mean_se(pooled)
        best = [
            max((e["metrics"]["normalized_score"] for e in r["_evals"] if e["kind"] == "returns"), default=math.nan)
            for r in recs
        ]
        table[key] = {"mean": m, "se": se, "best": float(np.nanmean(best)) if best else math.nan, "seeds": len(recs)}
    return table


def aggregates(results: list[dict[str, Any]], reps: int = 2000, seed: int = 0) -> dict[str, dict[str, Any]]:
    """Per arm: mean, median, IQM and optimality gap over tasks x seeds with 95% stratified
    bootstrap intervals (rliable). Scores are normalized scores / 100."""
    require("report", "the suite report")
    import rliable.library as rly
    import rliable.metrics as rm

    tasks = sorted({r["task"] for r in results})
    arms = sorted({r["arm"] for r in results})
    matrices: dict[str, np.ndarray] = {}
    for arm in arms:
        per_task = []
        for task in tasks:
            recs = sorted((r for r in results if r["arm"] == arm and r["task"] == task), key=lambda r: r["seed"])
            per_task.append([np.mean(final10(r)) / 100.0 for r in recs])
        n = min(len(x) for x in per_task) if per_task else 0
        if n:
            matrices[arm] = np.array([x[:n] for x in per_task]).T  # (seeds, tasks)
    if not matrices:
        return {}

    def agg(x: np.ndarray) -> np.ndarray:
        return np.array(
            [rm.aggregate_mean(x), rm.aggregate_median(x), rm.aggregate_iqm(x), rm.aggregate_optimality_gap(x)]
        )

    np.random.seed(seed)
    point, ci = rly.get_interval_estimates(matrices, agg, reps=reps)
    names = ("mean", "median", "iqm", "optimality_gap")
    return {
        arm: {
            n: {"value": float(point[arm][i]), "ci": [float(ci[arm][0][i]), float(ci[arm][1][i])]}
            for i, n in enumerate(names)
        }
        | {"matrix": matrices[arm].tolist()}
        for arm in matrices
    }


def maze_runs(results: list[dict[str, Any]]) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """(result, trajectories.json) of every maze run that recorded its final evaluations."""
    out = []
    for r in results:
        path = Path(r["_dir"]) / "trajectories.json"
        if path.is_file():
            out.append((r, json.loads(path.read_text())))
    return out


MAZE_GOAL_LABELS = ("reward 4", "reward 2", "reward 1", "no goal")  # goals 0, 1, 2 and -1


def maze_goal_shares(results: list[dict[str, Any]], task: str | None = None) -> dict[str, dict[str, float]]:
    """arm -> share of its recorded episodes (all seeds; ``task``: that dataset variant's runs
    only) ending at each goal, and the episode count."""
    goals: dict[str, list[int]] = defaultdict(list)
    for r, traj in maze_runs(results):
        if task is None or r["task"] == task:
            goals[r["arm"]].extend(traj["goals"])
    out = {}
    for arm, gs in sorted(goals.items()):
        shares = {label: gs.count(g) / len(gs) for label, g in zip(MAZE_GOAL_LABELS, (0, 1, 2, -1))}
        out[arm] = {**shares, "episodes": float(len(gs))}
    return out


def maze_dataset_start(ds: Dataset) -> tuple[float, float]:
    """The start of the layout a maze dataset was collected on (older files: the default's)."""
    from a2pr_core.envs.maze import DEFAULT_START

    x, y = getattr(ds, "metadata", {}).get("maze", {}).get("start", DEFAULT_START)
    return (float(x), float(y))


def maze_start_actions(ds: Dataset, radius: float = 0.5) -> dict[str, Any]:
    """Where the dataset's actions near the start point on average: the mean action over the
    transitions within ``radius`` of the start, its length, and its cosine with the direction
    from the start to each goal. At the start, a deterministic policy fitted by mean squared
    error (the BC term of TD3+BC, and of A2PR's actor) regresses to this mean, not to the
    majority's mode; where it goes from there depends on the states it then reaches."""
    from a2pr_core.envs.maze import DEFAULT_GOALS

    start = np.asarray(maze_dataset_start(ds), dtype=np.float64)
    near = np.linalg.norm(ds.observations[:, :2] - start, axis=1) < radius
    mean = ds.actions[near].astype(np.float64).mean(0)
    cos = []
    for goal in DEFAULT_GOALS:
        to_goal = np.asarray(goal) - start
        cos.append(float(mean @ to_goal / (np.linalg.norm(mean) * np.linalg.norm(to_goal))))
    return {
        "transitions": int(near.sum()),
        "mean_action": mean.tolist(),
        "length": float(np.linalg.norm(mean)),
        "cos": cos,
    }


def final10_value(rec: dict[str, Any], key: str) -> float:
    """The mean of ``key`` over the cell's last 10 value evaluations (NaN without any)."""
    vals = [e["metrics"][key] for e in rec["_evals"] if e["kind"] == "value"][-10:]
    return float(np.mean(vals)) if vals else math.nan


def maze_datasets(results: list[dict[str, Any]], tasks: Sequence[str], data_dir: Path | None) -> dict[str, Dataset]:
    """Each maze variant of ``tasks`` read once, at the cells' dataset size (made by the factory
    when missing: its collection is seeded, so any machine makes the same file), for the
    start-action table and the trajectory figure."""
    sizes = {r.get("dataset_size") for r in results}
    size = sizes.pop() if len(sizes) == 1 else None
    from a2pr_core.data import load_dataset

    return {t: load_dataset(t, data_dir=data_dir, size=size) for t in tasks}
