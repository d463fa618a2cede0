"""Registers a2pr's own Gymnasium environments (ids under the ``a2pr/`` namespace)."""

from __future__ import annotations

import gymnasium as gym

if "a2pr/MultiTargetMaze-v0" not in gym.registry:
    gym.register(
        id="a2pr/MultiTargetMaze-v0",
        entry_point="a2pr_core.envs.maze:MultiTargetMazeEnv",
    )
