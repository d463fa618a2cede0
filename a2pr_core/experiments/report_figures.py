"""The suite report's figures (matplotlib, written as PNG): learning curves, value curves,
noise bars, performance profiles and the maze trajectory figure, one colour per arm throughout."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from a2pr_core.experiments.report_data import (
    MAZE_GOAL_LABELS,
    final10,
    maze_dataset_start,
    maze_goal_shares,
    maze_runs,
    mean_se,
)
from a2pr_core.experiments.suites import Profile, Suite
from a2pr_core.extras import require

if TYPE_CHECKING:
    from a2pr_core.data import Dataset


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
        means = [mean_se([x for r in results if r["arm"] == a for x in final10(r, kind, sigma)]) for a in arms]
        ax.bar(np.arange(len(arms)) + j * width, [m for m, _ in means], width, yerr=[s for _, s in means], label=label)
    ax.set_xticks(np.arange(len(arms)) + width * len(sigmas) / 2, arms)
    ax.set_ylabel("normalized score")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


ARM_COLORS = {"a2pr": "#d62728", "td3bc": "#1f77b4", "iql": "#2ca02c"}
# goal index (0, 1, 2 as in MAZE_GOAL_LABELS; -1 no goal) -> colour, for dataset and policy alike
MAZE_GOAL_COLORS = {0: "#d62728", 1: "#1f77b4", 2: "#2ca02c", -1: "#7f7f7f"}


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
    runs = [(r, t) for r, t in maze_runs(results) if r["task"] == task]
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


def suite_figures(
    suite: Suite,
    profile: Profile,
    results: list[dict[str, Any]],
    agg: dict[str, dict[str, Any]],
    figures_dir: Path,
    commit: str,
) -> list[Path]:
    """The suite's learning curves; its performance profiles (given aggregates), value curves
    (given value evaluations) and clean-vs-noisy bars (a noise suite); in this order."""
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
    return figs


def maze_figures(
    suite: Suite,
    profile: Profile,
    results: list[dict[str, Any]],
    datasets: dict[str, Dataset],
    figures_dir: Path,
    commit: str,
) -> list[Path]:
    """One trajectory figure per maze variant in ``datasets`` (task -> its dataset), in its order."""
    return [
        maze_figure(
            results,
            figures_dir / f"{suite.name}_trajectories_{t}.png",
            f"{t}: dataset and recorded trajectories ({profile.name}, {commit})",
            t,
            ds,
        )
        for t, ds in datasets.items()
    ]
