"""``a2pr up --compare td3bc``: the same run for other algorithms, side by side, and what they learned.

The comparison runs train next to the main run on the same learner (same task, dataset, seed,
steps and evaluation settings; the task preset's hyperparameters, not the main run's
``--set`` overrides) and the evaluators evaluate every checkpoint of each. When all have ended,
:func:`finish` rolls each final policy out on the maze (``maze_trajectories``: the suites'
final-evaluation episodes), draws one picture (the arena with every policy's paths, then the
normalized score and the value-estimation error ``Q - Monte-Carlo`` against steps, from the
evaluators' reports) and prints one verdict line: where each policy goes.
"""

from __future__ import annotations

import argparse
import dataclasses
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

from a2pr_core.config import ALGORITHMS

LABELS = {"a2pr": "A2PR", "td3bc": "TD3+BC", "iql": "IQL", "a2pr_sac": "A2PR-SAC"}
COLORS = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd")
TRAJECTORY_EPISODES = 10


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--compare",
        default="",
        metavar="ALGO[,ALGO]",
        help="also train these algorithms on the same task, side by side, and end with a picture and a "
        f"verdict line of where each policy goes (maze only; choices: {', '.join(ALGORITHMS)})",
    )
    p.add_argument(
        "--compare-out",
        type=Path,
        default=None,
        help="the comparison's PNG (default: compare-<run ids>.png under the learner root)",
    )


def compare_algorithms(args: argparse.Namespace) -> list[str]:
    algos = [a.strip() for a in str(getattr(args, "compare", "") or "").split(",") if a.strip()]
    for a in algos:
        if a not in ALGORITHMS:
            raise ValueError(f"--compare: expected algorithms among {', '.join(ALGORITHMS)}, got {a!r}")
    if algos and args.task != "maze":
        raise ValueError(f"--compare: draws maze trajectories, expected --task maze, got {args.task!r}")
    return algos


def submit(client: Any, spec: Any, algos: list[str], after: str, stop: threading.Event) -> list[Any]:
    """Start one run per algorithm, like ``spec`` but for that algorithm (preset hyperparameters),
    once the run ``after`` has left ``pending`` (it makes a missing dataset: made once, not twice)."""
    if not algos:
        return []
    while not stop.is_set() and client.get(after).state.value == "pending":
        time.sleep(0.5)
    runs = []
    for algo in algos:
        run = client.start_training(dataclasses.replace(spec, algorithm=algo, overrides={}))
        print(
            f"submitted {run.run_id} ({algo} on {spec.dataset or spec.task}, {spec.steps} steps: the comparison)",
            flush=True,
        )
        runs.append(run)
    return runs


def _wait(client: Any, run_ids: list[str], stop: threading.Event, evaluating: bool, timeout: float) -> None:
    """Until every run has ended, then (``evaluating``) until the evaluators reported on each final
    checkpoint or ``timeout`` seconds passed."""
    while not stop.is_set() and not all(client.get(r).state.ended for r in run_ids):
        time.sleep(1.0)
    deadline = time.monotonic() + timeout
    pending = list(run_ids) if evaluating else []
    while pending and not stop.is_set() and time.monotonic() < deadline:
        run = client.get(pending[0])
        if run.last_checkpoint_step < 0 or any(
            e.step == run.last_checkpoint_step and e.kind.value == "returns" for e in run.latest_evaluations
        ):
            pending.pop(0)
            continue
        time.sleep(1.0)


def _goal_phrase(goals: list[int], rewards: tuple[float, ...]) -> str:
    counts = Counter(goals)
    parts = [
        (f"the reward-{rewards[g]:g} goal" if g >= 0 else "no goal") + f" in {n}/{len(goals)}"
        for g, n in sorted(counts.items(), key=lambda kv: -kv[1])
    ]
    return ", ".join(parts)


def finish(
    client: Any,
    handler: Any,
    run_ids: list[str],
    stop: threading.Event,
    args: argparse.Namespace,
    evaluating: bool,
    console_url: str | None = None,
) -> Path:
    """Wait for the runs, then draw the picture, print the console's address beside it (when the
    learner serves one) and the verdict line. Returns the PNG's path.

    ``evaluating``: evaluations are still coming (the evaluator, or the learner itself, is up);
    without them the curves stay empty and the verdict stands on the final rollouts alone."""
    from a2pr_core.checkpoint import list_checkpoints
    from a2pr_core.envs.maze import DEFAULT_GOAL_REWARDS
    from a2pr_core.experiments.cell_records import maze_trajectories

    print(f"\nwaiting for {len(run_ids)} runs to end and their final evaluations ...", flush=True)
    _wait(client, run_ids, stop, evaluating, timeout=args.final_eval_timeout)
    if not evaluating:
        print("no evaluator is running: the curves stay empty, the paths are rolled out here", flush=True)
    rewards = tuple(float(r) for r in DEFAULT_GOAL_REWARDS)
    rows = []
    for i, run_id in enumerate(run_ids):
        run = client.get(run_id)
        checkpoints = list_checkpoints(handler.run_dir(run_id) / "checkpoints")
        if not checkpoints:
            print(f"{run_id}: no checkpoint to roll out ({run.state.value})", flush=True)
            continue
        step, path = checkpoints[-1]
        traj = maze_trajectories(path, int(run.train_config.get("seed", 0)), TRAJECTORY_EPISODES)
        results, _ = client.evaluations(run_id)
        rows.append(
            {
                "run": run,
                "label": LABELS.get(run.spec.algorithm, run.spec.algorithm),
                "color": COLORS[i % len(COLORS)],
                "step": step,
                "traj": traj,
                "scores": [(e.step, e.normalized_score) for e in results if e.kind.value == "returns"],
                "errors": [(e.step, e.value_error_mean) for e in results if e.kind.value == "value"],
            }
        )
    root = Path(handler.root_dir)
    out = args.compare_out or root / f"compare-{'-'.join(run_ids)}.png"
    _plot(rows, out, rewards)
    for row in rows:
        for f in row["run"].mcap_files:
            print(f"MCAP      {root / f}   ({row['label']}, run {row['run'].run_id})")
    print(f"picture   {out}   (paths of each final policy; score and value error against steps)")
    if console_url:
        again = (
            f"a2pr learner serve --root {root} serves it again"
            if getattr(args, "exit_when_done", False)
            else "Ctrl-C stops it"
        )
        print(f"console   {console_url}#/run/{run_ids[0]}   (the runs' live pages in a browser; {again})")
    verdict = "; ".join(
        f"{row['label']} (step {row['step']}) goes to {_goal_phrase(row['traj']['goals'], rewards)} episodes "
        f"(mean return {sum(row['traj']['returns']) / len(row['traj']['returns']):.2f})"
        for row in rows
    )
    print(f"verdict   {verdict}", flush=True)
    return out


def _plot(rows: list[dict[str, Any]], out: Path, rewards: tuple[float, ...]) -> None:
    from a2pr_core.data.paths import atomic_path
    from a2pr_core.envs.maze import ARENA_SIZE, DEFAULT_GOALS, DEFAULT_START
    from a2pr_core.extras import require

    require("report", "the comparison's picture")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    fig, (maze, score, error) = plt.subplots(1, 3, figsize=(15, 4.8), dpi=110)
    maze.add_patch(Rectangle((0, 0), ARENA_SIZE, ARENA_SIZE, fill=False, lw=3, ec="#444"))
    for (x, y), r in zip(DEFAULT_GOALS, rewards):
        maze.add_patch(Circle((x, y), 0.5, color="#999", alpha=0.3, lw=0))
        maze.annotate(f"r={r:g}", (x, y), textcoords="offset points", xytext=(10, 8), fontsize=10, weight="bold")
    maze.plot(*DEFAULT_START, marker="o", ms=8, color="k", zorder=5)
    for row in rows:
        for k, path in enumerate(row["traj"]["trajectories"]):
            xy = [(p[0], p[1]) for p in path]
            maze.plot(
                [p[0] for p in xy],
                [p[1] for p in xy],
                color=row["color"],
                lw=1,
                alpha=0.6,
                label=row["label"] if k == 0 else None,
            )
        steps = [s for s, v in row["scores"] if v is not None]
        score.plot(steps, [v for _, v in row["scores"] if v is not None], "o-", color=row["color"], label=row["label"])
        steps = [s for s, v in row["errors"] if v is not None]
        error.plot(steps, [v for _, v in row["errors"] if v is not None], "o-", color=row["color"], label=row["label"])
    maze.set_xlim(-0.3, ARENA_SIZE + 0.3)
    maze.set_ylim(-0.3, ARENA_SIZE + 0.3)
    maze.set_aspect("equal")
    maze.set_title(f"final policies, {TRAJECTORY_EPISODES} episodes each")
    maze.legend(loc="lower right", fontsize=8)
    score.set_title("normalized score (evaluators)")
    score.set_xlabel("gradient steps")
    score.axhline(100, color="#999", lw=0.8, ls=":")
    error.set_title("value error: critic Q - Monte-Carlo return")
    error.set_xlabel("gradient steps")
    error.axhline(0, color="#999", lw=0.8, ls=":")
    for ax in (score, error):
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
