"""The maze dataset's goal shares (by transitions and by trajectories) and reference scores."""

from __future__ import annotations

import numpy as np
import pytest

from a2pr_core.data.factory.maze_data import MAZE_SHARES, collect_maze, maze_reference_scores
from a2pr_core.envs.maze import DEFAULT_GOALS


@pytest.fixture(scope="module")
def maze_100k():
    return collect_maze(100_000, seed=0, progress=False)


def _episode_ends(d: dict[str, np.ndarray]) -> np.ndarray:
    return np.flatnonzero(d["terminals"] | d["timeouts"])


def test_shares_by_transitions_are_5_45_50(maze_100k) -> None:
    transitions, stats = maze_100k
    d = transitions.data
    assert len(transitions) == 100_000
    goals = np.asarray(DEFAULT_GOALS)
    # Recount from the arrays: each transition belongs to the goal its episode ends nearest to.
    ends = _episode_ends(d)
    starts = np.r_[0, ends[:-1] + 1]
    final_goal = np.argmin(np.linalg.norm(d["next_observations"][ends, None, :2] - goals[None], axis=2), axis=1)
    lengths = ends - starts + 1
    by_transitions = np.bincount(final_goal, weights=lengths, minlength=3) / lengths.sum()
    np.testing.assert_allclose(by_transitions, MAZE_SHARES, atol=0.005)
    np.testing.assert_allclose(stats["shares_by_transitions"], MAZE_SHARES, atol=0.002)
    assert stats["reached_goal_rate"] > 0.97


def test_shares_by_trajectories_are_close_to_5_45_50(maze_100k) -> None:
    transitions, stats = maze_100k
    goals_of = np.asarray(stats["episode_goals"])
    by_trajectories = np.bincount(goals_of, minlength=3) / goals_of.size
    np.testing.assert_allclose(by_trajectories, stats["shares_by_trajectories"])
    # The reward-4 goal is the furthest, so its (longer) episodes are a little fewer than 5%.
    np.testing.assert_allclose(by_trajectories, MAZE_SHARES, atol=0.01)
    assert by_trajectories[0] < MAZE_SHARES[0]
    assert stats["trajectories"] == goals_of.size == len(_episode_ends(transitions.data))


def test_rewards_match_the_goal_reached(maze_100k) -> None:
    transitions, _ = maze_100k
    d = transitions.data
    assert set(np.unique(d["rewards"])) <= {0.0, 1.0, 2.0, 4.0}
    np.testing.assert_array_equal(d["rewards"] > 0, d["terminals"])


def test_reference_scores() -> None:
    ref = maze_reference_scores(episodes=20)
    assert ref["best_goal"] == 4.0
    assert 0.0 <= ref["random"] < 0.5


def test_task_registry_holds_the_measured_reference_scores() -> None:
    from a2pr_core.envs.tasks import ENVIRONMENTS

    ref = maze_reference_scores(episodes=100)
    assert ENVIRONMENTS["maze"].ref_min_score == ref["random"]
    assert ENVIRONMENTS["maze"].ref_max_score == ref["best_goal"]


def _mean_lateral_deviation(transitions, stats) -> float:
    """Mean over episodes of the largest distance from the straight start-goal line."""
    d = transitions.data
    ends = _episode_ends(d)
    starts = np.r_[0, ends[:-1] + 1]
    goals = np.asarray(DEFAULT_GOALS)
    devs = []
    for s, e, g in zip(starts, ends, stats["episode_goals"]):
        p = d["observations"][s : e + 1, :2]
        line = goals[g] - p[0]
        normal = np.array([-line[1], line[0]]) / np.linalg.norm(line)
        devs.append(np.abs((p - p[0]) @ normal).max())
    return float(np.mean(devs))


def test_variants_differ_only_in_spread() -> None:
    """maze-tight < maze < maze-wide in how far each goal's trajectories stray from the straight
    line; all three keep the 5/45/50 shares and reach the goal they head for."""
    from a2pr_core.data.factory.maze_data import MAZE_VARIANTS, maze_variant

    spread = {}
    for name in ("maze-tight", "maze", "maze-wide"):
        transitions, stats = collect_maze(10_000, seed=0, controller=maze_variant(name), progress=False)
        np.testing.assert_allclose(stats["shares_by_transitions"], MAZE_SHARES, atol=0.01)
        assert stats["reached_goal_rate"] > 0.97, name
        assert stats["controller"]["noise_sigma"] == MAZE_VARIANTS[name].noise_sigma
        spread[name] = _mean_lateral_deviation(transitions, stats)
    assert spread["maze-tight"] < 0.5 * spread["maze"] and spread["maze"] < 0.75 * spread["maze-wide"], spread
    with pytest.raises(ValueError, match="unknown maze variant 'maze-x'"):
        maze_variant("maze-x")


def test_default_variant_is_the_unchanged_maze_dataset() -> None:
    from a2pr_core.data.factory.maze_data import maze_variant

    a, _ = collect_maze(3000, seed=0, progress=False)
    b, _ = collect_maze(3000, seed=0, controller=maze_variant("maze"), progress=False)
    for k in a.data:
        np.testing.assert_array_equal(a.data[k], b.data[k])


def test_maze_behind_puts_the_reward_4_goal_behind_the_data_mean_action(tmp_path) -> None:
    """The maze-behind task: its environment starts at (2.5, 2.5), its dataset is collected from
    there with the default spread, and the mean dataset action within 0.5 of the start points
    away from the reward-4 goal (cosine <= 0.3; docs/results.md's table: -0.98 at 100k), while on
    the default layout it points at it."""
    from a2pr_core.data.factory.catalog import make_dataset
    from a2pr_core.data.loaders import load_dataset_file
    from a2pr_core.envs.maze import BEHIND_START
    from a2pr_core.envs.registration import layout_start
    from a2pr_core.envs.tasks import make_env, parse_task
    from a2pr_core.experiments.report_data import maze_start_actions

    spec = parse_task("maze-behind")
    assert spec.env_id == "a2pr/MultiTargetMazeBehind-v0" and layout_start(spec.env_id) == BEHIND_START == (2.5, 2.5)
    env = make_env(spec.env_id)
    obs, _ = env.reset(seed=0)
    assert np.all(np.abs(obs[:2] - np.asarray(BEHIND_START)) <= 0.1)
    env.close()
    cos = {}
    for task in ("maze", "maze-behind"):
        ds = load_dataset_file(make_dataset(task, size=20_000, seed=0, data_dir=tmp_path, progress=False))
        np.testing.assert_allclose(ds.metadata["maze"]["shares_by_transitions"], MAZE_SHARES, atol=0.02)
        assert ds.metadata["maze"]["reached_goal_rate"] > 0.97
        assert ds.metadata["env_id"] == parse_task(task).env_id
        cos[task] = maze_start_actions(ds)["cos"][0]
    assert cos["maze-behind"] <= 0.3 and cos["maze"] >= 0.9, cos
