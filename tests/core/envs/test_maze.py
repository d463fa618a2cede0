"""The multiple-target maze: spaces, goals, rewards, termination, walls and time limit."""

from __future__ import annotations

import numpy as np
import pytest

from a2pr_core.envs.maze import DEFAULT_GOAL_REWARDS, DEFAULT_GOALS, DEFAULT_START, MultiTargetMazeEnv
from a2pr_core.envs.tasks import make_env


def test_registered_with_the_paper_layout() -> None:
    env = make_env("a2pr/MultiTargetMaze-v0")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (4,) and env.action_space.shape == (2,)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    u = env.unwrapped
    np.testing.assert_array_equal(u.goals, [[1, 1], [6, 1], [1, 6]])
    np.testing.assert_array_equal(u.goal_rewards, [4, 2, 1])
    # The reward-4 goal is not the nearest to the start.
    dist = np.linalg.norm(u.goals - u.start, axis=1)
    assert np.argmin(dist) != np.argmax(u.goal_rewards)


def test_reset_is_seeded_with_small_start_noise() -> None:
    env = MultiTargetMazeEnv()
    a, _ = env.reset(seed=3)
    b, _ = env.reset(seed=3)
    c, _ = env.reset(seed=4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.all(np.abs(a[:2] - np.asarray(DEFAULT_START)) <= 0.1) and np.all(a[2:] == 0)
    np.testing.assert_array_equal(env.data.qpos, c[:2])
    np.testing.assert_array_equal(env.data.qvel, c[2:])


@pytest.mark.parametrize("goal", range(3))
def test_reaching_a_goal_pays_its_reward_and_terminates(goal: int) -> None:
    env = MultiTargetMazeEnv()
    env.reset(seed=0)
    target = np.asarray(DEFAULT_GOALS[goal])
    ret, steps = 0.0, 0
    while True:
        pos, vel = env.data.qpos.copy(), env.data.qvel.copy()
        action = np.clip(2.0 * (target - pos) - 0.5 * vel, -1, 1)
        obs, reward, terminated, truncated, info = env.step(action)
        ret += reward
        steps += 1
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert reward == DEFAULT_GOAL_REWARDS[goal] == ret and info["goal"] == goal
    assert np.linalg.norm(obs[:2] - target) < 0.5
    assert steps < 100


def test_no_reward_away_from_goals_and_time_limit_truncates() -> None:
    env = MultiTargetMazeEnv(max_episode_steps=10)
    env.reset(seed=0)
    for t in range(10):
        _, reward, terminated, truncated, _ = env.step(np.zeros(2))
        assert reward == 0.0 and not terminated
        assert truncated == (t == 9)


def test_walls_keep_the_point_inside() -> None:
    env = MultiTargetMazeEnv(max_episode_steps=1000, goals=((1.0, 1.0),), goal_rewards=(1.0,))
    env.reset(seed=0)
    for _ in range(150):
        obs, *_ = env.step(np.array([1.0, 1.0]))
    assert 6.5 < obs[0] < 7.0 and 6.5 < obs[1] < 7.0


def test_force_moves_the_point_with_bounded_speed() -> None:
    env = MultiTargetMazeEnv()
    obs0, _ = env.reset(seed=0)
    for _ in range(30):
        obs, *_ = env.step(np.array([-1.0, 0.0]))
    assert obs[0] < obs0[0] - 1.0 and abs(obs[1] - obs0[1]) < 1e-9
    assert 1.5 < -obs[2] <= 2.0  # top speed gear / damping = 2


def test_constructor_arguments_and_validation() -> None:
    env = MultiTargetMazeEnv(goals=((2.0, 2.0), (5.0, 5.0)), goal_rewards=(1.0, 3.0), start=(3.0, 3.0))
    obs, _ = env.reset(seed=0)
    assert np.linalg.norm(obs[:2] - [3, 3]) < 0.2
    env.set_state(np.array([5.0, 5.2]), np.zeros(2))
    _, reward, terminated, _, _ = env.step(np.zeros(2))
    assert reward == 3.0 and terminated
    with pytest.raises(ValueError, match="goal_rewards"):
        MultiTargetMazeEnv(goals=((1.0, 1.0),), goal_rewards=(1.0, 2.0))
    with pytest.raises(ValueError, match="start"):
        MultiTargetMazeEnv(start=(9.0, 1.0))
