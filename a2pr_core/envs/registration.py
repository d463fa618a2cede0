"""Registers a2pr's own Gymnasium environments (ids under the ``a2pr/`` namespace)."""

from __future__ import annotations

import gymnasium as gym

from a2pr_core.envs.maze import BEHIND_START, DEFAULT_START

if "a2pr/MultiTargetMaze-v0" not in gym.registry:
    gym.register(
        id="a2pr/MultiTargetMaze-v0",
        entry_point="a2pr_core.envs.maze:MultiTargetMazeEnv",
    )
if "a2pr/MultiTargetMazeBehind-v0" not in gym.registry:
    gym.register(
        id="a2pr/MultiTargetMazeBehind-v0",
        entry_point="a2pr_core.envs.maze:MultiTargetMazeEnv",
        kwargs={"start": BEHIND_START},
    )


def layout_start(env_id: str) -> tuple[float, float]:
    """The start of the registered maze environment ``env_id`` (its ``start`` argument)."""
    x, y = gym.spec(env_id).kwargs.get("start", DEFAULT_START)
    return (float(x), float(y))
