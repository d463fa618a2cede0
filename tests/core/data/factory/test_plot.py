"""The maze picture, drawn from a dataset and from a policy's own trajectories."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from a2pr_core.data.factory.plot import dataset_trajectories, plot_maze_trajectories


def test_dataset_trajectories_split_at_terminals_timeouts_and_the_end() -> None:
    obs = np.arange(14, dtype=np.float32).reshape(7, 2)
    terminals = np.array([0, 1, 0, 0, 0, 0, 0], bool)
    timeouts = np.array([0, 0, 0, 1, 0, 0, 0], bool)
    trajs = dataset_trajectories(obs, terminals, timeouts)
    assert [len(t) for t in trajs] == [2, 2, 3]
    np.testing.assert_array_equal(trajs[1], obs[2:4])


def test_plot_policy_trajectories(tmp_path: Path) -> None:
    t = np.linspace(0, 1, 30)[:, None]
    trajs = [np.hstack([4 - 3 * t, 4 - 3 * t]), np.hstack([4 + 2 * t, 4 - 3 * t])]
    out = plot_maze_trajectories(trajs, tmp_path / "policy.png", title="policy rollouts")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    assert [p.name for p in tmp_path.iterdir()] == ["policy.png"]
