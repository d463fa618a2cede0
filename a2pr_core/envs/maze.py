"""The multiple-target maze of A2PR's low-quality experiments, as a MuJoCo Gymnasium env.

A point mass (a sphere on two slide joints) moves in a walled 7 x 7 arena. Observation:
``(x, y, vx, vy)``; action in ``[-1, 1]^2``: the force along x and y (scaled by ``gear``,
against viscous joint damping, so the top speed is ``gear / damping``). Three goals, by
default at (1, 1), (6, 1) and (1, 6) with rewards 4, 2 and 1 (docs/algorithm.md section 6):
reaching one (centre within ``goal_radius``) pays its reward and terminates the episode; every
other step pays 0. The default start (4, 4) is 4.24 from the reward-4 goal and 3.61 from the
two others, so the best goal is not the nearest; ``a2pr/MultiTargetMazeBehind-v0`` starts at
``BEHIND_START`` instead. Episodes are truncated after ``max_episode_steps``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

DEFAULT_GOALS: tuple[tuple[float, float], ...] = ((1.0, 1.0), (6.0, 1.0), (1.0, 6.0))
DEFAULT_GOAL_REWARDS: tuple[float, ...] = (4.0, 2.0, 1.0)
DEFAULT_START: tuple[float, float] = (4.0, 4.0)
# The ``maze-behind`` layout: the same arena, goals and rewards, the start on the diagonal
# between the reward-4 goal and the two others, so that the reward-4 goal lies behind the way the
# data's majority heads from the start (2.12 away, the others 3.81). docs/results.md ("A maze
# that can decide its claim") gives the reason and the dataset's start-action table.
BEHIND_START: tuple[float, float] = (2.5, 2.5)
ARENA_SIZE = 7.0  # the free space is [0, ARENA_SIZE]^2
AGENT_RADIUS = 0.2


def _mjcf(gear: float, damping: float, timestep: float, goals: Sequence[Sequence[float]] | np.ndarray) -> str:
    half = ARENA_SIZE / 2
    t = 0.1  # wall half-thickness
    walls = [
        ("south", half, -t, half + 2 * t, t),
        ("north", half, ARENA_SIZE + t, half + 2 * t, t),
        ("west", -t, half, t, half + 2 * t),
        ("east", ARENA_SIZE + t, half, t, half + 2 * t),
    ]
    wall_xml = "\n".join(
        f'    <geom name="wall_{n}" type="box" pos="{x} {y} 0.25" size="{sx} {sy} 0.25" '
        f'rgba="0.35 0.35 0.4 1" contype="1" conaffinity="1"/>'
        for n, x, y, sx, sy in walls
    )
    goal_xml = "\n".join(
        f'    <site name="goal_{i}" type="cylinder" pos="{g[0]} {g[1]} 0.01" size="0.5 0.005" rgba="0.2 0.7 0.2 0.5"/>'
        for i, g in enumerate(goals)
    )
    return f"""
<mujoco model="multi_target_maze">
  <option timestep="{timestep}" gravity="0 0 0" integrator="implicitfast"/>
  <worldbody>
    <light pos="{half} {half} 10" dir="0 0 -1"/>
    <geom name="floor" type="plane" pos="{half} {half} 0" size="{half + 0.5} {half + 0.5} 0.1"
          rgba="0.92 0.92 0.9 1" contype="0" conaffinity="0"/>
{wall_xml}
{goal_xml}
    <body name="agent" pos="0 0 {AGENT_RADIUS}">
      <joint name="slide_x" type="slide" axis="1 0 0" damping="{damping}"/>
      <joint name="slide_y" type="slide" axis="0 1 0" damping="{damping}"/>
      <geom name="agent" type="sphere" size="{AGENT_RADIUS}" mass="1" rgba="0.8 0.2 0.2 1"
            contype="1" conaffinity="1"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="force_x" joint="slide_x" gear="{gear}" ctrlrange="-1 1" ctrllimited="true"/>
    <motor name="force_y" joint="slide_y" gear="{gear}" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


class MultiTargetMazeEnv(gym.Env):
    """Point mass, three rewarded goals, terminate on reaching one (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        goals: Sequence[Sequence[float]] = DEFAULT_GOALS,
        goal_rewards: Sequence[float] = DEFAULT_GOAL_REWARDS,
        start: Sequence[float] = DEFAULT_START,
        *,
        goal_radius: float = 0.5,
        start_noise: float = 0.1,
        max_episode_steps: int = 200,
        frame_skip: int = 5,
        gear: float = 4.0,
        damping: float = 2.0,
        timestep: float = 0.01,
        render_mode: str | None = None,
    ) -> None:
        if len(goals) != len(goal_rewards) or not goals:
            raise ValueError(
                f"goals/goal_rewards: expected one reward per goal, got {len(goals)} goals and "
                f"{len(goal_rewards)} rewards"
            )
        if max_episode_steps <= 0:
            raise ValueError(f"max_episode_steps: expected a positive count, got {max_episode_steps}")
        self.goals = np.asarray(goals, dtype=np.float64).reshape(-1, 2)
        self.goal_rewards = np.asarray(goal_rewards, dtype=np.float64)
        self.start = np.asarray(start, dtype=np.float64).reshape(2)
        for name, p in [("start", self.start), *[(f"goals[{i}]", g) for i, g in enumerate(self.goals)]]:
            if not np.all((p >= AGENT_RADIUS) & (p <= ARENA_SIZE - AGENT_RADIUS)):
                raise ValueError(f"{name}: {p.tolist()} is outside the arena [0, {ARENA_SIZE}]^2")
        self.goal_radius = float(goal_radius)
        self.start_noise = float(start_noise)
        self.max_episode_steps = int(max_episode_steps)
        self.frame_skip = int(frame_skip)
        self.render_mode = render_mode
        self.model = mujoco.MjModel.from_xml_string(_mjcf(gear, damping, timestep, self.goals))
        self.data = mujoco.MjData(self.model)
        self.dt = timestep * self.frame_skip
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        bound = np.array([ARENA_SIZE, ARENA_SIZE, np.inf, np.inf])
        self.observation_space = spaces.Box(-bound, bound, dtype=np.float64)
        self._elapsed = 0
        self._renderer: Any = None

    # qpos / qvel are the point's (x, y) and (vx, vy): a dataset stores them as infos/qpos, qvel.
    def _obs(self) -> np.ndarray:
        return np.concatenate([self.data.qpos, self.data.qvel]).astype(np.float64)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        noise = self.np_random.uniform(-self.start_noise, self.start_noise, size=2)
        self.data.qpos[:] = self.start + noise
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        self._elapsed = 0
        return self._obs(), {}

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Put the point at ``qpos`` with velocity ``qvel`` (for Monte-Carlo returns from states)."""
        self.data.qpos[:] = qpos
        self.data.qvel[:] = qvel
        mujoco.mj_forward(self.model, self.data)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.data.ctrl[:] = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        mujoco.mj_step(self.model, self.data, nstep=self.frame_skip)
        self._elapsed += 1
        obs = self._obs()
        dist = np.linalg.norm(self.goals - obs[:2], axis=1)
        reached = np.flatnonzero(dist < self.goal_radius)
        goal = int(reached[np.argmin(dist[reached])]) if reached.size else -1
        reward = float(self.goal_rewards[goal]) if goal >= 0 else 0.0
        terminated = goal >= 0
        truncated = not terminated and self._elapsed >= self.max_episode_steps
        return obs, reward, terminated, truncated, {"goal": goal}

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, 480, 480)
        self._renderer.update_scene(self.data)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
