"""Pictures of the multiple-target maze: map, goals and trajectories (dataset's or a policy's)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from a2pr_core.data.paths import atomic_path
from a2pr_core.envs.maze import ARENA_SIZE, DEFAULT_GOAL_REWARDS, DEFAULT_GOALS, DEFAULT_START
from a2pr_core.extras import require

_GOAL_COLORS = ("#d62728", "#1f77b4", "#2ca02c")


def plot_maze_trajectories(
    trajectories: Sequence[np.ndarray],
    out_png: Path,
    title: str = "multiple-target maze",
    *,
    goals: Sequence[Sequence[float]] = DEFAULT_GOALS,
    goal_rewards: Sequence[float] = DEFAULT_GOAL_REWARDS,
    start: Sequence[float] = DEFAULT_START,
    colors: Sequence[str] | None = None,
    goal_radius: float = 0.5,
    alpha: float = 0.35,
) -> Path:
    """Draw the walled arena, the goals (labelled with their rewards), the start and each
    trajectory (an array of ``(x, y)`` rows, or of observations whose first two columns are x, y).
    ``colors`` gives one colour per trajectory (default: all grey-blue). Returns ``out_png``.
    """
    require("report", "plotting")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    fig, ax = plt.subplots(figsize=(5.2, 5.2), dpi=120)
    ax.add_patch(Rectangle((0, 0), ARENA_SIZE, ARENA_SIZE, fill=False, lw=4, ec="#444"))
    for i, traj in enumerate(trajectories):
        xy = np.asarray(traj, dtype=np.float64)[:, :2]
        color = colors[i] if colors is not None else "#4c72b0"
        ax.plot(xy[:, 0], xy[:, 1], color=color, lw=0.8, alpha=alpha)
    for i, (goal, r) in enumerate(zip(goals, goal_rewards)):
        g = (float(goal[0]), float(goal[1]))
        c = _GOAL_COLORS[i % len(_GOAL_COLORS)]
        ax.add_patch(Circle(g, goal_radius, color=c, alpha=0.25, lw=0))
        ax.plot(*g, marker="*", ms=16, color=c, mec="k", mew=0.6, zorder=5)
        ax.annotate(f"r={r:g}", g, textcoords="offset points", xytext=(8, 8), fontsize=10, weight="bold")
    start_xy = (float(start[0]), float(start[1]))
    ax.plot(*start_xy, marker="o", ms=9, color="k", zorder=5)
    ax.annotate("start", start_xy, textcoords="offset points", xytext=(8, -12), fontsize=9)
    ax.set_xlim(-0.3, ARENA_SIZE + 0.3)
    ax.set_ylim(-0.3, ARENA_SIZE + 0.3)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    out_png = Path(out_png)
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return out_png


def dataset_trajectories(observations: np.ndarray, terminals: np.ndarray, timeouts: np.ndarray) -> list[np.ndarray]:
    """Split a D4RL-layout dataset's observations into per-episode ``(x, y)`` arrays."""
    ends = np.flatnonzero(np.asarray(terminals) | np.asarray(timeouts))
    out, start = [], 0
    for end in ends:
        out.append(np.asarray(observations[start : end + 1, :2]))
        start = int(end) + 1
    if start < len(observations):
        out.append(np.asarray(observations[start:, :2]))
    return out


def plot_maze_dataset(path: Path, out_png: Path, *, max_trajectories: int = 400) -> Path:
    """Draw (up to ``max_trajectories`` of) a maze dataset's trajectories, coloured by goal."""
    from a2pr_core.data.factory.catalog import read_hdf5, read_metadata

    data = read_hdf5(path)
    meta = read_metadata(path)
    trajs = dataset_trajectories(data["observations"], data["terminals"], data["timeouts"])
    goals_of = meta.get("maze", {}).get("episode_goals") or [0] * len(trajs)
    idx = np.linspace(0, len(trajs) - 1, min(max_trajectories, len(trajs))).astype(int)
    shares = meta.get("maze", {}).get("shares_by_transitions")
    title = f"maze dataset: {len(trajs)} trajectories"
    if shares:
        title += " (" + " / ".join(f"{100 * s:.0f}%" for s in shares) + " of transitions)"
    return plot_maze_trajectories(
        [trajs[i] for i in idx],
        out_png,
        title=title,
        colors=[_GOAL_COLORS[goals_of[i] % 3] for i in idx],
        start=meta.get("maze", {}).get("start", DEFAULT_START),
    )


def plot_zoo_curves(
    runs: dict[str, dict],
    out_png: Path,
    *,
    targets: dict[str, float] | None = None,
    planned_steps: int | None = None,
) -> Path:
    """Learning curves of zoo runs: ``runs`` maps an env name to its ``evals.json`` (the lean or
    SB3 trainer's), drawn as the deterministic evaluation return of each snapshot (mean +- std)
    and the mean training-episode return, one panel per env; ``targets`` draws a dashed line at
    each env's expert return; a run short of ``planned_steps`` is titled "in progress"."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    names = list(runs)
    fig, axes = plt.subplots(1, max(1, len(names)), figsize=(4.6 * max(1, len(names)), 3.6), dpi=110, squeeze=False)
    for ax, env in zip(axes[0], names):
        snaps = sorted(runs[env]["snapshots"], key=lambda s: s["step"])
        steps = np.array([s["step"] for s in snaps], float)
        mean = np.array([s["return_mean"] for s in snaps])
        std = np.array([s["return_std"] for s in snaps])
        ax.plot(steps, mean, color="#1f77b4", lw=1.5, label="eval (deterministic)")
        ax.fill_between(steps, mean - std, mean + std, color="#1f77b4", alpha=0.2, lw=0)
        train = [(s["step"], s["train_return_mean"]) for s in snaps if s.get("train_return_mean") is not None]
        if train:
            ax.plot(*zip(*train), color="#ff7f0e", lw=1, alpha=0.8, label="training episodes")
        if targets and env in targets:
            ax.axhline(targets[env], color="#2ca02c", ls="--", lw=1, label=f"expert target {targets[env]:g}")
        done = int(steps.max()) if len(steps) else 0
        status = (
            f" (in progress: {done:,} of {planned_steps:,} steps)" if planned_steps and done < planned_steps else ""
        )
        ax.set_title(f"{runs[env].get('env_id', env)}{status}", fontsize=9)
        ax.set_xlabel("env steps")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:g}k" if x else "0"))
        ax.set_ylabel("return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    with atomic_path(Path(out_png)) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return Path(out_png)
