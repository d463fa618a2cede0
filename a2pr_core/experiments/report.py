"""Suite reports: the paper's table format, reliable aggregates, figures, claims, RESULTS.md.

Table cells are the normalized score's mean and standard error over the final 10 evaluations
and all seeds (the paper's main table); the best evaluation is a separate column. Aggregates
over tasks x seeds use rliable's stratified bootstrap (95% intervals for mean, median, IQM and
optimality gap) and performance profiles.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter, defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from a2pr_core.experiments.suites import SUITES, Profile, Suite
from a2pr_core.extras import require

if TYPE_CHECKING:
    from a2pr_core.data import Dataset


def load_results(root: Path, suite: Suite, profile: Profile) -> list[dict[str, Any]]:
    """Every published cell of ``suite`` under the results tree ``root``
    (``<profile>/<suite>/<arm>/<task>/seed_<n>/``, runner.result_dir)."""
    base = Path(root) / profile.name / suite.name
    out = []
    for res in sorted(base.glob("*/*/seed_*/result.json")):
        rec = json.loads(res.read_text())
        rec["_dir"] = str(res.parent)
        rec["_evals"] = [json.loads(x) for x in (res.parent / "evals.jsonl").read_text().splitlines() if x.strip()]
        out.append(rec)
    return out


def _final10(rec: dict[str, Any], kind: str = "returns", sigma: float | None = None) -> list[float]:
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
        pooled = [x for r in recs for x in _final10(r, kind, sigma)]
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
            per_task.append([np.mean(_final10(r)) / 100.0 for r in recs])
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


# ---------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------


def _plt():
    require("report", "the suite report's plots")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _task_grid(
    plt: Any, tasks: Sequence[str], width: float = 4.5, height: float = 3.4, cols: int = 4
) -> tuple[Any, list[Any]]:
    """One panel per task, at most ``cols`` to a row; unused panels hidden."""
    ncols = max(1, min(cols, len(tasks)))
    nrows = max(1, math.ceil(len(tasks) / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(width * ncols, height * nrows), squeeze=False)
    flat = [ax for row in axes for ax in row]
    for ax in flat[len(tasks) :]:
        ax.set_visible(False)
    return fig, flat[: len(tasks)]


def _save(plt: Any, fig: Any, out_png: Path, title: str, bottom: float = 0.0, top: float = 1.0) -> Path:
    """Title, lay out (the height below ``bottom`` and above ``top`` left free, for a figure
    legend and a title over two-line panel titles) and write."""
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, bottom, 1, top))
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def arm_color(arm: str, arms: Sequence[str]) -> str:
    """One colour per arm in every panel and figure of a report (a panel without some arm must
    not shift the others' colours)."""
    if arm in ARM_COLORS:
        return ARM_COLORS[arm]
    others = [a for a in sorted(arms) if a not in ARM_COLORS]
    return _OTHER_ARM_COLORS[others.index(arm) % len(_OTHER_ARM_COLORS)]


_OTHER_ARM_COLORS = ("C1", "C4", "C5", "C6", "C8", "C9", "C7")  # tab10 without ARM_COLORS' three


def _legend_of_all(axes: Sequence[Any], fontsize: float) -> None:
    """A legend on the first panel naming every line of every panel (an arm missing from the
    first panel is still named)."""
    seen: dict[str, Any] = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            seen.setdefault(label, handle)
    if seen:
        axes[0].legend(list(seen.values()), list(seen), fontsize=fontsize)


def learning_curves(results: list[dict[str, Any]], out_png: Path, title: str) -> Path:
    """Normalized score over training per task: the mean over seeds, a band of one standard error."""
    plt = _plt()
    tasks = sorted({r["task"] for r in results})
    fig, axes = _task_grid(plt, tasks)
    arms = sorted({r["arm"] for r in results})
    for ax, task in zip(axes, tasks):
        for arm in arms:
            curves = []
            for r in results:
                if r["task"] == task and r["arm"] == arm:
                    pts = [(e["step"], e["metrics"]["normalized_score"]) for e in r["_evals"] if e["kind"] == "returns"]
                    curves.append(pts)
            if not curves:
                continue
            n = min(len(c) for c in curves)
            steps = np.array([p[0] for p in curves[0][:n]])
            ys = np.array([[p[1] for p in c[:n]] for c in curves])
            m = ys.mean(0)
            se = ys.std(0, ddof=1) / np.sqrt(len(ys)) if len(ys) > 1 else np.zeros_like(m)
            color = arm_color(arm, arms)
            ax.plot(steps, m, label=arm, color=color)
            ax.fill_between(steps, m - se, m + se, alpha=0.25, color=color)
        ax.set_title(task)
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("normalized score")
        ax.grid(alpha=0.3)
    _legend_of_all(axes, fontsize=8)
    return _save(plt, fig, out_png, title)


def value_curves(results: list[dict[str, Any]], out_png: Path, title: str) -> Path:
    """Critic's Q estimate (solid) against the Monte-Carlo true value (dashed), per arm and task."""
    plt = _plt()
    tasks = sorted({r["task"] for r in results})
    fig, axes = _task_grid(plt, tasks, width=5.0, height=3.6)
    arms = sorted({r["arm"] for r in results})
    for ax, task in zip(axes, tasks):
        for arm in arms:
            rows = [
                [
                    (e["step"], e["metrics"]["q_estimate_mean"], e["metrics"]["mc_true_mean"])
                    for e in r["_evals"]
                    if e["kind"] == "value"
                ]
                for r in results
                if r["arm"] == arm and r["task"] == task
            ]
            rows = [x for x in rows if x]
            if not rows:
                continue
            n = min(len(x) for x in rows)
            a = np.array([x[:n] for x in rows])
            color = arm_color(arm, arms)
            ax.plot(a[0, :, 0], a[:, :, 1].mean(0), color=color, label=f"{arm} Q estimate")
            ax.plot(a[0, :, 0], a[:, :, 2].mean(0), color=color, linestyle="--", label=f"{arm} Monte-Carlo true")
        ax.set_title(task)
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("value")
        ax.grid(alpha=0.3)
    _legend_of_all(axes, fontsize=7)
    return _save(plt, fig, out_png, title)


def noise_bars(results: list[dict[str, Any]], out_png: Path, title: str) -> Path:
    plt = _plt()
    arms = sorted({r["arm"] for r in results})
    sigmas = sorted({e["noise_sigma"] for r in results for e in r["_evals"] if e["kind"] == "noisy"})
    fig, ax = plt.subplots(figsize=(5, 3.4))
    width = 0.8 / (1 + len(sigmas))
    for j, (label, kind, sigma) in enumerate(
        [("clean", "returns", None)] + [(f"sigma={s:g}", "noisy", s) for s in sigmas]
    ):
        means = [mean_se([x for r in results if r["arm"] == a for x in _final10(r, kind, sigma)]) for a in arms]
        ax.bar(np.arange(len(arms)) + j * width, [m for m, _ in means], width, yerr=[s for _, s in means], label=label)
    ax.set_xticks(np.arange(len(arms)) + width * len(sigmas) / 2, arms)
    ax.set_ylabel("normalized score")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def _maze_runs(results: list[dict[str, Any]]) -> list[tuple[dict[str, Any], dict[str, Any]]]:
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
    for r, traj in _maze_runs(results):
        if task is None or r["task"] == task:
            goals[r["arm"]].extend(traj["goals"])
    out = {}
    for arm, gs in sorted(goals.items()):
        shares = {label: gs.count(g) / len(gs) for label, g in zip(MAZE_GOAL_LABELS, (0, 1, 2, -1))}
        out[arm] = {**shares, "episodes": float(len(gs))}
    return out


ARM_COLORS = {"a2pr": "#d62728", "td3bc": "#1f77b4", "iql": "#2ca02c"}
# goal index (0, 1, 2 as in MAZE_GOAL_LABELS; -1 no goal) -> colour, for dataset and policy alike
MAZE_GOAL_COLORS = {0: "#d62728", 1: "#1f77b4", 2: "#2ca02c", -1: "#7f7f7f"}


def maze_dataset_start(ds: Dataset) -> tuple[float, float]:
    """The start of the layout a maze dataset was collected on (older files: the default's)."""
    from a2pr_core.envs.maze import DEFAULT_START

    x, y = getattr(ds, "metadata", {}).get("maze", {}).get("start", DEFAULT_START)
    return (float(x), float(y))


def _draw_maze(
    ax: Any,
    trajectories: Sequence[np.ndarray],
    colors: Sequence[str],
    title: str,
    alpha: float,
    start: Sequence[float],
) -> None:
    """The walled arena, goals with their rewards, the start and the trajectories, on ``ax``."""
    from matplotlib.patches import Circle, Rectangle

    from a2pr_core.envs.maze import ARENA_SIZE, DEFAULT_GOAL_REWARDS, DEFAULT_GOALS

    ax.add_patch(Rectangle((0, 0), ARENA_SIZE, ARENA_SIZE, fill=False, lw=3, ec="#444"))
    for traj, color in zip(trajectories, colors):
        xy = np.asarray(traj, dtype=np.float64).reshape(-1, 2)
        ax.plot(xy[:, 0], xy[:, 1], color=color, lw=0.6, alpha=alpha)
    for g, r in zip(DEFAULT_GOALS, DEFAULT_GOAL_REWARDS):
        ax.add_patch(Circle(g, 0.5, color="#999", alpha=0.3, lw=0))
        ax.plot(*g, marker="*", ms=13, color="gold", mec="k", mew=0.6, zorder=5)
        ax.annotate(f"r={r:g}", g, textcoords="offset points", xytext=(7, 7), fontsize=9, weight="bold")
    ax.plot(*start, marker="o", ms=7, color="k", zorder=5)
    ax.set_xlim(-0.3, ARENA_SIZE + 0.3)
    ax.set_ylim(-0.3, ARENA_SIZE + 0.3)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)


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


def maze_dataset_trajectories(ds: Dataset) -> tuple[list[np.ndarray], list[int]]:
    """Every trajectory of a maze dataset and the goal each heads to."""
    from a2pr_core.data.factory.plot import dataset_trajectories

    trajs = dataset_trajectories(ds.observations, ds.terminals, ds.timeouts)
    goals = list(ds.metadata.get("maze", {}).get("episode_goals") or [0] * len(trajs))
    return trajs, goals


def maze_figure(results: list[dict[str, Any]], out_png: Path, title: str, task: str, dataset: Dataset) -> Path:
    """The paper's trajectory figure for one dataset variant: every dataset trajectory
    (coloured by the goal it heads to), then each arm's recorded trajectories (all seeds; the
    policy at each log step of the last 10% of training), coloured by the goal each one reached
    in the same colours, so that a panel reads as "which goal" at a glance."""
    from matplotlib.lines import Line2D

    plt = _plt()
    runs = [(r, t) for r, t in _maze_runs(results) if r["task"] == task]
    arms = sorted({r["arm"] for r, _ in runs})
    fig, axes = plt.subplots(1, 1 + len(arms), figsize=(4.2 * (1 + len(arms)), 4.7), squeeze=False)
    trajs, goals = maze_dataset_trajectories(dataset)
    _draw_maze(
        axes[0][0],
        trajs,
        [MAZE_GOAL_COLORS.get(int(g), MAZE_GOAL_COLORS[-1]) for g in goals],
        f"dataset {task}: all {len(trajs)} trajectories\n(colour: the goal each heads to)",
        alpha=0.15,
        start=maze_dataset_start(dataset),
    )
    shares = maze_goal_shares(results, task)
    for ax, arm in zip(axes[0][1:], arms):
        tr = [np.asarray(x) for r, t in runs if r["arm"] == arm for x in t["trajectories"]]
        reached = [int(g) for r, t in runs if r["arm"] == arm for g in t["goals"]]
        seeds = sorted({r["seed"] for r, _ in runs if r["arm"] == arm})
        _draw_maze(
            ax,
            tr,
            [MAZE_GOAL_COLORS.get(g, MAZE_GOAL_COLORS[-1]) for g in reached],
            f"{arm}: {len(tr)} episodes, seeds {seeds}\nreward-4 goal in {shares[arm]['reward 4']:.0%}",
            alpha=0.25,
            start=maze_dataset_start(dataset),
        )
    handles = [
        Line2D([], [], color=MAZE_GOAL_COLORS[g], lw=2, label=label)
        for label, g in zip(MAZE_GOAL_LABELS, (0, 1, 2, -1))
    ]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
    return _save(plt, fig, out_png, title, bottom=0.06, top=0.95)


def performance_profiles(agg: dict[str, dict[str, Any]], out_png: Path, title: str) -> Path:
    import rliable.library as rly

    plt = _plt()
    matrices = {arm: np.asarray(v["matrix"]) for arm, v in agg.items()}
    taus = np.linspace(-0.1, 1.2, 60)
    profiles, cis = rly.create_performance_profile(matrices, taus, reps=500)
    fig, ax = plt.subplots(figsize=(5, 3.4))
    for arm, prof in profiles.items():
        color = arm_color(arm, list(profiles))
        ax.plot(taus, prof, label=arm, color=color)
        ax.fill_between(taus, cis[arm][0], cis[arm][1], alpha=0.2, color=color)
    ax.set_xlabel("normalized score / 100 (tau)")
    ax.set_ylabel("fraction of runs with score > tau")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


# ---------------------------------------------------------------------------------------------
# Claims and the markdown report
# ---------------------------------------------------------------------------------------------


def _shown(x: float, spec: str) -> str:
    """``x`` formatted with ``spec``, or what a nan means here: no cells of that arm yet."""
    return "no cells yet" if math.isnan(x) else format(x, spec)


def _at_least(x: float, y: float) -> bool | None:
    """``x >= y``, or None (not decided) where either side has no cells yet (nan)."""
    return None if math.isnan(x) or math.isnan(y) else bool(x >= y)


def _all(parts: Sequence[bool | None]) -> bool | None:
    """Three-valued AND: False as soon as one part fails, None while any part is not decided."""
    if any(p is False for p in parts):
        return False
    return None if any(p is None for p in parts) else True


def _said(ok: bool | None) -> str:
    return {True: "holds", False: "fails", None: "not decided yet"}[ok]


def check_claim(suite: Suite, results: list[dict[str, Any]], planned_tasks: Sequence[str] = ()) -> tuple[str, str]:
    """('holds' | 'fails' | 'not decided yet' | ..., the numbers behind the verdict).

    A claim "on each task" fails as soon as one task fails, whatever the missing cells hold; it
    is not decided while a task lacks an arm it compares (``planned_tasks``: the profile's tasks,
    so that a task without any cell yet counts as not decided rather than being left out).
    """
    table = score_table(results)
    tasks = sorted({r["task"] for r in results} | set(planned_tasks))

    def score(task: str, arm: str) -> float:
        return table.get((task, arm), {}).get("mean", math.nan)

    if suite.record_trajectories:  # the maze suites
        # Per dataset variant; the claim holds where it holds on every variant.
        parts, oks = [], []
        for t in tasks:
            got = maze_goal_shares(results, t)
            shares = {arm: got.get(arm, {}).get("reward 4", math.nan) for arm in ("a2pr", "td3bc")}
            ok = _all([_at_least(shares["a2pr"], 0.8), _at_least(0.3, shares["td3bc"])])
            oks.append(ok)
            a2pr, td3bc = (_shown(shares[arm], ".0%") for arm in ("a2pr", "td3bc"))
            parts.append(f"{t}: A2PR {a2pr}, TD3+BC {td3bc} ({_said(ok)})")
        held = sum(ok is True for ok in oks)
        if None in oks:
            verdict = _said(None)
        else:
            verdict = (
                "holds" if held == len(oks) else "fails" if not held else f"holds on {held} of {len(oks)} variants"
            )
        return (verdict, "reward-4 goal reached in the recorded episodes: " + "; ".join(parts))
    if suite.name == "mixed":
        parts, oks = [], []
        for t in tasks:
            a, b, c = score(t, "a2pr"), score(t, "td3bc"), score(t, "iql")
            beats_iql = None if math.isnan(a) or math.isnan(c) else bool(a > c)
            oks.append(_all([_at_least(a, 1.5 * b), beats_iql]))
            parts.append(f"{t}: A2PR {_shown(a, '.1f')}, TD3+BC {_shown(b, '.1f')}, IQL {_shown(c, '.1f')}")
        return (_said(_all(oks)), "; ".join(parts))
    if suite.name == "locomotion":
        oks = [_all([_at_least(score(t, "a2pr"), score(t, b)) for b in ("td3bc", "iql")]) for t in tasks]
        return (
            _said(_all(oks)),
            "; ".join(
                f"{t}: A2PR {_shown(score(t, 'a2pr'), '.1f')}, TD3+BC {_shown(score(t, 'td3bc'), '.1f')}, "
                f"IQL {_shown(score(t, 'iql'), '.1f')} ({_said(ok)})"
                for t, ok in zip(tasks, oks)
            ),
        )
    if suite.name == "value":
        arms = sorted({r["arm"] for r in results})
        err = {
            arm: np.mean([r.get("value_abs_error_mean", math.nan) for r in results if r["arm"] == arm]) for arm in arms
        }
        # The signed error says which way a critic is off (over- or underestimation), over the
        # same final-10 value evaluations.
        signed = {
            arm: np.mean(
                [
                    np.mean([e["metrics"]["value_error_mean"] for e in r["_evals"] if e["kind"] == "value"][-10:])
                    for r in results
                    if r["arm"] == arm
                ]
            )
            for arm in arms
        }
        ok = err.get("a2pr", math.inf) <= err.get("td3bc", -math.inf)
        return (
            "holds" if ok else "fails",
            ", ".join(f"{a} mean |Q - MC| {err[a]:.2f} (mean Q - MC {signed[a]:+.2f})" for a in arms),
        )
    if suite.name == "noise":
        sigma = suite.noise_sigmas[0]
        t = score_table(results, "noisy", sigma)
        a = float(np.nanmean([v["mean"] for (task, arm), v in t.items() if arm == "a2pr"]))
        b = float(np.nanmean([v["mean"] for (task, arm), v in t.items() if arm == "td3bc"]))
        return ("holds" if a >= b else "fails", f"under sigma={sigma:g}: A2PR {a:.1f} vs TD3+BC {b:.1f}")
    if suite.name == "ablation":
        full = np.nanmean([score(t, "a2pr") for t in tasks])
        others = {
            arm: np.nanmean([score(t, arm) for t in tasks])
            for arm in sorted({r["arm"] for r in results})
            if arm != "a2pr"
        }
        ok = all(full >= v for v in others.values())
        se = max((v.get("se", 0.0) for v in table.values()), default=0.0)
        gap = max((abs(full - v) for v in others.values()), default=0.0)
        noise = (
            (
                f" (every difference, at most {gap:.2f}, is within the standard errors of up to {se:.2f}: "
                "the arms are indistinguishable here)"
            )
            if gap < se
            else ""
        )
        return (
            "holds" if ok else "fails",
            f"full A2PR {full:.1f}; " + ", ".join(f"{a} {v:.1f}" for a, v in others.items()) + noise,
        )
    if suite.name == "threshold":
        present = {r["arm"] for r in results}  # in the suite's order of eps_A, not alphabetical
        by = {arm.label: np.nanmean([score(t, arm.label) for t in tasks]) for arm in suite.arms if arm.label in present}
        best = max(by.values())
        zero = by.get("eps+0", math.nan)
        ok = bool(zero >= best - 2 * max(table.get((tasks[0], "eps+0"), {}).get("se", 0.0), 1e-9))
        return ("holds" if ok else "fails", ", ".join(f"{a} {v:.1f}" for a, v in by.items()))
    if suite.name in ("sac", "official-vs-paper"):
        # Not a pass/fail claim: the two arms side by side per task, and whether their
        # difference is outside two standard errors of the difference.
        base, other = (arm.label for arm in suite.arms[:2])
        parts = []
        for t in tasks:
            ra, rb = table.get((t, base), {}), table.get((t, other), {})
            if not ra or not rb:
                continue
            diff = rb["mean"] - ra["mean"]
            se = math.hypot(ra["se"], rb["se"])
            apart = "apart" if abs(diff) > 2 * se else "within two standard errors"
            parts.append(
                f"{t}: {base} {ra['mean']:.1f} ± {ra['se']:.1f}, {other} {rb['mean']:.1f} ± {rb['se']:.1f} "
                f"({other} - {base} = {diff:+.1f}, {apart})"
            )
        return ("reported", "; ".join(parts))
    return ("n/a", "; ".join(f"{t}/{a}: {v['mean']:.1f}" for (t, a), v in sorted(table.items())))


def _final10_value(rec: dict[str, Any], key: str) -> float:
    """The mean of ``key`` over the cell's last 10 value evaluations (NaN without any)."""
    vals = [e["metrics"][key] for e in rec["_evals"] if e["kind"] == "value"][-10:]
    return float(np.mean(vals)) if vals else math.nan


# Claims of the paper read from the locomotion runs, beside the main table's: (name, claim).
LOCOMOTION_SIDE_CLAIMS: tuple[tuple[str, str], ...] = (
    (
        "value estimation",
        "on halfcheetah-medium, A2PR's mean absolute error of Q against the Monte-Carlo return <= TD3+BC's and "
        "IQL's, and its Monte-Carlo true Q >= theirs",
    ),
    (
        "noisy states",
        "with N(0, 1) noise on every observation, A2PR's normalized score >= TD3+BC's on each medium, "
        "medium-replay and medium-expert task",
    ),
)


def locomotion_side_claims(results: list[dict[str, Any]], planned_tasks: Sequence[str]) -> list[tuple[str, str]]:
    """The verdict and its numbers for each of ``LOCOMOTION_SIDE_CLAIMS``, from the same cells.

    Value estimation (the paper's figure, on halfcheetah-medium): over each cell's last 10 value
    evaluations, the mean absolute error of the critic's estimate ``Q(s, pi(s))`` against the
    Monte-Carlo return of the rollout from ``s`` ("true Q"), and that return, averaged over seeds.
    Noisy states (the paper's appendix): the final-10 normalized score under sigma = 1, per task.
    A verdict is "not decided yet" while a compared cell is missing."""
    out = []
    vtask = "halfcheetah-medium"

    def per_arm(key: str) -> dict[str, float]:
        return {
            arm: float(np.mean([_final10_value(r, key) for r in results if r["arm"] == arm and r["task"] == vtask]))
            if any(r["arm"] == arm and r["task"] == vtask for r in results)
            else math.nan
            for arm in ("a2pr", "td3bc", "iql")
        }

    if vtask in planned_tasks:
        err, true_q = per_arm("value_abs_error_mean"), per_arm("mc_true_mean")
        ok = _all(
            [_at_least(err[b], err["a2pr"]) for b in ("td3bc", "iql")]
            + [_at_least(true_q["a2pr"], true_q[b]) for b in ("td3bc", "iql")]
        )
        numbers = ", ".join(
            f"{a}: |Q - MC| {_shown(err[a], '.1f')}, true Q {_shown(true_q[a], '.1f')}"
            for a in ("a2pr", "td3bc", "iql")
        )
    else:
        ok, numbers = None, f"{vtask} is not among this profile's tasks"
    out.append((_said(ok), f"{vtask}: {numbers}"))
    noisy = score_table(results, "noisy", 1.0)
    sel = [t for t in planned_tasks if t.split("-", 1)[1] in ("medium", "medium-replay", "medium-expert")]

    def nscore(t: str, arm: str) -> float:
        return noisy.get((t, arm), {}).get("mean", math.nan)

    oks = [_at_least(nscore(t, "a2pr"), nscore(t, "td3bc")) for t in sel]
    out.append(
        (
            _said(_all(oks)) if sel else _said(None),
            "; ".join(
                f"{t}: A2PR {_shown(nscore(t, 'a2pr'), '.1f')} vs TD3+BC {_shown(nscore(t, 'td3bc'), '.1f')}"
                for t in sel
            )
            or "no medium, medium-replay or medium-expert task in this profile",
        )
    )
    return out


def table2_markdown(results: list[dict[str, Any]], tasks: Sequence[str], profile: Profile) -> list[str]:
    """The paper's Table 2 layout for ``tasks``: ours (final 10, mean ± standard error over the
    last 10 evaluations and the seeds) beside the paper's A2PR, TD3+BC and IQL columns."""
    from a2pr_core.experiments.paper_numbers import A2PR_2024_SE, table2

    table = score_table(results)
    arms = (("a2pr", "A2PR"), ("td3bc", "TD3+BC"), ("iql", "IQL"))

    def ours(t: str, a: str) -> str:
        v = table.get((t, a))
        return f"{v['mean']:.1f} ± {v['se']:.1f} (n={v['seeds']})" if v else "—"

    def theirs(t: str, a: str) -> str:
        x = table2(t, a)
        if math.isnan(x):
            return "—"
        return f"{x:.2f} ± {A2PR_2024_SE[t]:.2f}" if a == "a2pr" else f"{x:.1f}"

    lines = [
        "The paper's Table 2 layout, ours beside the paper's (D4RL normalized score). Comparable: the "
        "scale, the task names and the averaging (final 10 evaluations). Not comparable: the data (a2pr's "
        "own D4RL-style datasets on Gymnasium's v5 MuJoCo, docs/datasets.md, against D4RL's -v2 files), the "
        f"length ({profile.steps:,} steps against 1,000,000) and the seeds ({len(profile.seeds)} against 5); "
        "the paper's baseline columns are "
        "the numbers it quotes from their own papers. What carries over is each row's order, not its values.",
        "",
        "| task | "
        + " | ".join(f"{n} (ours)" for _, n in arms)
        + " | "
        + " | ".join(f"{n} (paper)" for _, n in arms)
        + " |",
        "|---" * 7 + "|",
    ]
    for t in tasks:
        lines.append(
            f"| {t} | "
            + " | ".join(ours(t, a) for a, _ in arms)
            + " | "
            + " | ".join(theirs(t, a) for a, _ in arms)
            + " |"
        )
    return lines + [""]


def paper_table(results: list[dict[str, Any]]) -> list[str]:
    """Ours beside the published numbers under the same task and arm names (markdown lines;
    none when no published number matches)."""
    from a2pr_core.experiments.paper_numbers import paper_scores

    table = score_table(results)
    rows, cited = [], {}
    for (task, arm), v in sorted(table.items()):
        for score, src in paper_scores(task, arm):
            cited[src.citation] = src.protocol
            rows.append(
                f"| {task} | {arm} | {v['mean']:.1f} ± {v['se']:.1f} (n={v['seeds']}) | {score:.1f} | {src.citation} |"
            )
    if not rows:
        return []
    return (
        [
            "Ours beside the published numbers for the same names (different data and length: the scale "
            "and the task are comparable, the values are not; see `a2pr_core/experiments/paper_numbers.py`):",
            "",
            "| task | arm | ours (final 10) | published | source |",
            "|---|---|---|---|---|",
        ]
        + rows
        + [""]
        + [f"- {c}: {p}." for c, p in cited.items()]
        + [""]
    )


def ledger_markdown(results: list[dict[str, Any]]) -> list[str]:
    """Per cell: the commit that trained it, its steps, core-hours and CPU hours (collapsed)."""
    from a2pr_core.experiments.budget import recorded_hours

    if not results:
        return []
    hours = [recorded_hours(r) for r in results]
    total = sum(c for c, _ in hours)
    cpu = [u for _, u in hours if u is not None]
    cpu_text = f" ({sum(cpu):.2f} CPU hours over the {len(cpu)} cells that recorded them)" if cpu else ""
    lines = [
        f"Compute: {total:.2f} core-hours over {len(results)} cells{cpu_text}.",
        "",
        "<details><summary>every cell: commit, steps, core-hours, CPU hours</summary>",
        "",
        "| arm | task | seed | commit | steps | core-hours | CPU hours |",
        "|---|---|---|---|---|---|---|",
    ]
    for r, (ch, u) in sorted(zip(results, hours), key=lambda x: (x[0]["arm"], x[0]["task"], x[0]["seed"])):
        lines.append(
            f"| {r['arm']} | {r['task']} | {r['seed']} | {cell_commits(r)} | {r['steps']} | {ch:.2f} | "
            f"{'—' if u is None else f'{u:.2f}'} |"
        )
    return lines + [
        "",
        "commit: the code of each process that trained the cell, with the step it started from when "
        "a cell was stopped and resumed; one commit alone is the finishing process's (cells finished "
        "before runs were recorded: a resume is named in the commit that added the cell).",
        "",
        "</details>",
        "",
    ]


def run_commits(r: dict[str, Any]) -> list[str]:
    """Every commit that trained the cell ``r`` (its runs', else its one recorded commit)."""
    runs = r.get("runs") or [{"commit": r.get("commit", "unknown")}]
    return [str(x.get("commit") or "unknown") for x in runs]


def cell_commits(r: dict[str, Any]) -> str:
    """The ledger's commit cell: `abc1234`, or `abc1234` from 0, `def5678` from 80,000."""
    runs = r.get("runs") or []
    if len(runs) <= 1:
        return f"`{r.get('commit', 'unknown')}`"
    return ", ".join(f"`{c}` from {int(x['from_step']):,}" for c, x in zip(run_commits(r), runs))


def suite_markdown(
    suite: Suite,
    profile: Profile,
    results: list[dict[str, Any]],
    figures_dir: Path,
    commit: str,
    command: str,
    reps: int = 2000,
    rel: str | None = None,
    data_dir: Path | None = None,
) -> tuple[str, str]:
    """The suite's RESULTS.md section, and its verdict ("not run yet" without results)."""
    rel = rel if rel is not None else figures_dir.name
    commits = sorted({c for r in results for c in run_commits(r)})
    lines = [
        f"## `{suite.name}` — {suite.reproduces}",
        "",
        f"Profile `{profile.name}`, command `{command}`. {len(results)} of {len(suite.cells(profile))} cells"
        + (f", trained at commit(s) {', '.join(f'`{c}`' for c in commits)}" if commits else "")
        + f"; report written at commit `{commit}`.",
        "",
    ]
    if not results:
        return "\n".join(lines + ["No finished runs yet.", ""]), "not run yet"
    verdict, numbers = check_claim(suite, results, suite.tasks_for(profile))
    planned = len(suite.cells(profile))
    if len(results) < planned:  # a verdict on part of the grid is not the claim's
        verdict = f"{_partial_verdict(suite, profile, results, verdict)} (partial: {len(results)}/{planned} cells)"
    lines += [f"**Claim**: {suite.claim}. **Verdict: {verdict}** — {numbers}.", ""]
    for (name, claim), (side, side_numbers) in zip(LOCOMOTION_SIDE_CLAIMS, side_verdicts(suite, profile, results)):
        lines += [f"**Claim ({name})**: {claim}. **Verdict: {side}** — {side_numbers}.", ""]
    if suite.claim_arms is not None:
        beside = [a for a in suite.arms if a.label not in suite.claim_arms]
        lines += [
            "Beside the claim (in the tables, not in the verdict): "
            + "; ".join(f"`{a.label}`: {a.note}" for a in beside)
            + ".",
            "",
        ]
    table = score_table(results)
    tasks = sorted({t for t, _ in table})
    arms = sorted({a for _, a in table})
    lines.append(
        "| task | " + " | ".join(f"{a} (final 10)" for a in arms) + " | " + " | ".join(f"{a} best" for a in arms) + " |"
    )
    lines.append("|---" * (1 + 2 * len(arms)) + "|")
    for t in tasks:
        cells = [
            f"{table[(t, a)]['mean']:.1f} ± {table[(t, a)]['se']:.1f} (n={table[(t, a)]['seeds']})"
            if (t, a) in table
            else "—"
            for a in arms
        ]
        bests = [f"{table[(t, a)]['best']:.1f}" if (t, a) in table else "—" for a in arms]
        lines.append(f"| {t} | " + " | ".join(cells) + " | " + " | ".join(bests) + " |")
    lines.append("")
    lines += (
        (table2_markdown(results, suite.tasks_for(profile), profile) if suite.name == "locomotion" else [])
        or paper_table(results)
        or [
            "No published numbers under these task and arm names: `a2pr_core/experiments/paper_numbers.py` holds "
            "the tables transcribed so far (the D4RL tables of TD3+BC, IQL and A2PR), and this "
            f"suite reproduces {suite.reproduces}. What compares with the paper here is the claim's outcome, "
            "not the values.",
            "",
        ]
    )
    agg = aggregates(results, reps=reps)
    if agg:
        lines += [
            "Aggregates over tasks x seeds (normalized score / 100, 95% stratified-bootstrap CI, rliable):",
            "",
            "| arm | mean | median | IQM | optimality gap |",
            "|---|---|---|---|---|",
        ]
        for arm, v in agg.items():
            lines.append(
                f"| {arm} | "
                + " | ".join(
                    f"{v[k]['value']:.3f} [{v[k]['ci'][0]:.3f}, {v[k]['ci'][1]:.3f}]"
                    for k in ("mean", "median", "iqm", "optimality_gap")
                )
                + " |"
            )
        lines.append("")
    figs = [
        learning_curves(results, figures_dir / f"{suite.name}_curves.png", f"{suite.name} ({profile.name}, {commit})")
    ]
    if agg:
        figs.append(
            performance_profiles(agg, figures_dir / f"{suite.name}_profiles.png", f"{suite.name} performance profiles")
        )
    if any(e["kind"] == "value" for r in results for e in r["_evals"]):
        figs.append(
            value_curves(
                results,
                figures_dir / f"{suite.name}_value.png",
                f"{suite.name}: Q estimate vs Monte-Carlo true Q ({commit})",
            )
        )
    if suite.noise_sigmas:
        figs.append(
            noise_bars(results, figures_dir / f"{suite.name}_noise.png", f"{suite.name}: clean vs noisy ({commit})")
        )
    if suite.record_trajectories:
        sources = sorted({str(t.get("source", "final checkpoint")) for _, t in _maze_runs(results)})
        lines += [
            f"Where the recorded episodes end (all seeds; {', '.join(sources)}; "
            f"each step's episodes from the start state):",
            "",
            "| dataset | arm | episodes | " + " | ".join(MAZE_GOAL_LABELS) + " |",
            "|---" * (3 + len(MAZE_GOAL_LABELS)) + "|",
        ]
        maze_tasks = sorted({r["task"] for r, _ in _maze_runs(results)})
        for t in maze_tasks:
            for arm, v in maze_goal_shares(results, t).items():
                lines.append(
                    f"| {t} | {arm} | {int(v['episodes'])} | "
                    + " | ".join(f"{v[g]:.0%}" for g in MAZE_GOAL_LABELS)
                    + " |"
                )
        lines.append("")
        sizes = {r.get("dataset_size") for r in results}
        size = sizes.pop() if len(sizes) == 1 else None
        from a2pr_core.data import load_dataset

        # Each variant read once (made by the factory when missing: its collection is seeded, so any
        # machine makes the same file), for the start-action table and the trajectory figure.
        datasets = {t: load_dataset(t, data_dir=data_dir, size=size) for t in maze_tasks}
        lines += [
            "The dataset's mean action within 0.5 of the start, and its cosine with the direction to each "
            "goal (at the start, a policy fitted by mean squared error, as BC terms are, regresses to this "
            "mean; `report.maze_start_actions`):",
            "",
            "| dataset | transitions | mean action | length | "
            + " | ".join(f"cos to {g}" for g in MAZE_GOAL_LABELS[:3])
            + " |",
            "|---" * 7 + "|",
        ]
        for t in maze_tasks:
            sa = maze_start_actions(datasets[t])
            lines.append(
                f"| {t} | {sa['transitions']} | ({sa['mean_action'][0]:+.3f}, {sa['mean_action'][1]:+.3f}) | "
                f"{sa['length']:.3f} | " + " | ".join(f"{c:+.2f}" for c in sa["cos"]) + " |"
            )
        lines.append("")
        for t in maze_tasks:
            figs.append(
                maze_figure(
                    results,
                    figures_dir / f"{suite.name}_trajectories_{t}.png",
                    f"{t}: dataset and recorded trajectories ({profile.name}, {commit})",
                    t,
                    datasets[t],
                )
            )
    lines += ledger_markdown(results)
    lines += [" ".join(f"![{p.stem}]({rel}/{p.name})" for p in figs), ""]
    return "\n".join(lines), verdict


def side_verdicts(suite: Suite, profile: Profile, results: list[dict[str, Any]]) -> list[tuple[str, str]]:
    """The locomotion suite's side claims (``LOCOMOTION_SIDE_CLAIMS``; none for other suites),
    each read from the tasks whose every planned cell is in: "fails" as soon as one complete
    task fails it, "holds" only when every task is in; marked partial until then."""
    if suite.name != "locomotion":
        return []
    planned = Counter(c.task for c in suite.cells(profile))
    have = Counter(r["task"] for r in results)
    complete = [t for t in planned if have[t] >= planned[t]]
    tasks = list(planned)
    got = locomotion_side_claims([r for r in results if r["task"] in complete], tasks)
    if len(complete) == len(tasks):
        return got
    return [(f"{v} (partial: {len(complete)}/{len(tasks)} tasks)", n) for v, n in got]


def _partial_verdict(suite: Suite, profile: Profile, results: list[dict[str, Any]], verdict: str) -> str:
    """A claim fails on part of the grid only if it fails on the tasks whose every planned cell
    is in (a task's mean over one seed of three can still move); else it is not decided yet."""
    if verdict not in ("fails", "holds"):
        return verdict
    compared = suite.claim_arms
    planned = Counter(c.task for c in suite.cells(profile) if compared is None or c.arm.label in compared)
    have = Counter(r["task"] for r in results if compared is None or r["arm"] in compared)
    complete = [t for t in planned if have[t] >= planned[t]]
    if not complete:
        return "not decided yet"
    decided, _ = check_claim(suite, [r for r in results if r["task"] in complete], complete)
    return "fails" if decided == "fails" else "not decided yet"


def _anchor(suite: Suite) -> str:
    """GitHub's anchor for the suite's section heading."""
    heading = f"{suite.name} — {suite.reproduces}".lower()
    return "".join(c for c in heading.replace(" ", "-") if c.isalnum() or c in "-_")


def write_report(
    root: Path,
    profile: Profile,
    out_md: Path,
    figures_dir: Path,
    commit: str,
    suites: Sequence[str] | None = None,
    reps: int = 2000,
    data_dir: Path | None = None,
) -> Path:
    """RESULTS.md and its figures from the results tree ``root`` alone (runner.result_dir)."""
    from a2pr_core.experiments.suites import profile_suites

    names = list(suites or profile_suites(profile))
    from a2pr_core.data.paths import atomic_path

    parts = [
        "# a2pr results",
        "",
        "Numbers measured by `a2pr suite run` on a2pr's own D4RL-style datasets (see docs/datasets.md) "
        "and written by `a2pr suite report` from the results tree "
        f"(`{Path(root).name}/{profile.name}/<suite>/<arm>/<task>/seed_<n>/`, docs/results.md). "
        "Normalized scores use each dataset's reference scores. "
        "Table cells: mean ± standard error over the final 10 evaluations and all seeds; best evaluation separately.",
        "",
    ]
    summary = [
        f"| suite (profile `{profile.name}`) | claim | verdict | cells | core-hours spent | core-hours planned |",
        "|---|---|---|---|---|---|",
    ]
    sections = []
    spent, planned_total = 0.0, 0.0
    from a2pr_core.experiments import budget

    try:
        rates = budget.load_rates()
    except ValueError:  # no committed measurements here (an installed package): no plan column values
        rates = None
    for name in names:
        suite = SUITES[name]
        results = load_results(root, suite, profile)
        cmd = f"a2pr suite run {name} --profile {profile.name}"
        rel = os.path.relpath(figures_dir, out_md.parent)
        section, verdict = suite_markdown(
            suite, profile, results, figures_dir, commit, cmd, reps=reps, rel=rel, data_dir=data_dir
        )
        sections.append(section)
        hours = sum(budget.recorded_hours(r)[0] for r in results)
        spent += hours
        try:
            if rates is None:
                raise ValueError("no rates")
            planned = budget.suite_ledger(suite, profile, rates)["core_hours"]
            planned_total += planned
            planned_text = f"{planned:.2f}"
        except ValueError:  # an arm without a measured rate
            planned_text = "—"
        summary.append(
            f"| [`{name}`](#{_anchor(suite)}) | {suite.claim} | {verdict} | "
            f"{len(results)}/{len(suite.cells(profile))} | {hours:.2f} | {planned_text} |"
        )
        for (claim_name, claim), (side, _) in zip(LOCOMOTION_SIDE_CLAIMS, side_verdicts(suite, profile, results)):
            summary.append(f"| [`{name}`](#{_anchor(suite)}) {claim_name} | {claim} | {side} | (the same cells) | | |")
    summary.append(f"| total | | | | {spent:.2f} | {planned_total:.2f} |")
    if rates is not None:
        summary += [
            "",
            "Planned: `a2pr suite plan` over the committed rate measurements "
            f"({', '.join(f'`{s}`' for s in rates.sources)}); spent: the cells' own wall time x threads.",
        ]
    notes = Path(figures_dir) / f"notes_{profile.name}.md"  # hand-written findings (why a claim failed, ...)
    why = (
        ["", f"Why each verdict came out as it did: the last section (`{notes.name}`).", ""]
        if notes.is_file()
        else [""]
    )
    parts += summary + why + sections
    if notes.is_file():
        parts.append(notes.read_text())
    text = "\n".join(parts)
    out_md.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_md) as tmp:
        tmp.write_text(text)
    return out_md
