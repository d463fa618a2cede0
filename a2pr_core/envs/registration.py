"""Registers a2pr's own Gymnasium environments (ids under the ``a2pr/`` namespace)."""

from __future__ import annotations

import gymnasium as gym

from a2pr_core.envs.maze import BEHIND_START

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
