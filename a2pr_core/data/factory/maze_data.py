"""The ``maze`` dataset: noisy scripted controllers heading for the maze's three goals.

Each episode is driven by a PD controller towards one goal, through a random waypoint off the
straight line (so trajectories fan out as in the paper's figure), with Ornstein-Uhlenbeck
noise on the force. The goal of the next episode is the one furthest below its target share
of the transitions collected so far, so the data's shares by *transitions* are 5% / 45% / 50%
for (1, 1) / (6, 1) / (1, 6) up to one episode; the shares by *trajectories* follow from the
episode lengths (the reward-4 goal is the furthest, so its episodes are the longest and it
holds a little under 5% of the trajectories). Both are reported in the metadata.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from tqdm import tqdm

from a2pr_core.data.factory.collect import DTYPES, FIELDS, Transitions
from a2pr_core.envs.maze import DEFAULT_GOALS, DEFAULT_START, MultiTargetMazeEnv

# Target shares of the data heading to (1, 1), (6, 1), (1, 6) (docs/algorithm.md section 6).
MAZE_SHARES: tuple[float, ...] = (0.05, 0.45, 0.50)
MAZE_DEFAULT_SIZE = 100_000


@dataclass(frozen=True)
class ControllerConfig:
    """Noisy PD controller: ``u = clip(kp * (target - p) - kd * v + noise, -1, 1)``."""

    kp: float = 1.5
    kd: float = 0.6
    waypoint_offset_std: float = 0.8
    """Std of the waypoint's offset, perpendicular to the start-goal line, in arena units."""
    waypoint_radius: float = 0.6
    """Switch from the waypoint to the goal within this distance."""
    noise_sigma: float = 0.35
    noise_theta: float = 0.3
    """OU noise ``n <- n - theta * n + sigma * N(0, 1)`` per step."""


# The maze's dataset variants, fixed before any budget run (docs/results.md, "Maze variants"):
# the paper fixes the goals, rewards, shares and size but not how spread each goal's behaviour
# is, so three spreads bracket it. All three reach the goal they head for in >99% of episodes;
# the deviation from the straight start-goal line is ~0.15 (tight), ~0.55 (the default) and
# ~1.0 (wide) arena units (measured on 20k transitions, seed 0).
MAZE_VARIANTS: dict[str, ControllerConfig] = {
    "maze-tight": ControllerConfig(noise_sigma=0.1, waypoint_offset_std=0.2),
    "maze": ControllerConfig(),
    "maze-wide": ControllerConfig(noise_sigma=0.6, waypoint_offset_std=1.6),
    # The default spread on the maze-behind layout (a2pr_core/envs/maze.py BEHIND_START).
    "maze-behind": ControllerConfig(),
}
MAZE_VARIANT_TEXT: dict[str, str] = {
    "maze-tight": "each goal's behaviour a narrow lane (OU sigma 0.1, waypoint offset std 0.2)",
    "maze": "the default spread (OU sigma 0.35, waypoint offset std 0.8)",
    "maze-wide": "each goal's behaviour fanned out (OU sigma 0.6, waypoint offset std 1.6)",
    "maze-behind": "the default spread, from the start (2.5, 2.5): the reward-4 goal behind the majority's way",
}


def maze_variant(name: str) -> ControllerConfig:
    if name not in MAZE_VARIANTS:
        raise ValueError(f"name: unknown maze variant {name!r}; expected one of {sorted(MAZE_VARIANTS)}")
    return MAZE_VARIANTS[name]


class ScriptedController:
    """One episode's controller towards ``goal`` through a random waypoint."""

    def __init__(
        self,
        start: np.ndarray,
        goal: np.ndarray,
        rng: np.random.Generator,
        config: ControllerConfig = ControllerConfig(),
        noisy: bool = True,
    ) -> None:
        self.goal = np.asarray(goal, dtype=np.float64)
        self.rng = rng
        self.config = config
        self.noisy = noisy
        line = self.goal - start
        normal = np.array([-line[1], line[0]]) / (np.linalg.norm(line) + 1e-12)
        frac = rng.uniform(0.3, 0.7) if noisy else 0.5
        offset = rng.normal(0.0, config.waypoint_offset_std) if noisy else 0.0
        self.waypoint = np.clip(start + frac * line + offset * normal, 0.5, 6.5)
        self.target = self.waypoint if noisy else self.goal
        self.noise = np.zeros(2)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        pos, vel = obs[:2], obs[2:4]
        c = self.config
        if self.target is self.waypoint and np.linalg.norm(pos - self.waypoint) < c.waypoint_radius:
            self.target = self.goal
        u = c.kp * (self.target - pos) - c.kd * vel
        if self.noisy:
            self.noise = self.noise - c.noise_theta * self.noise + c.noise_sigma * self.rng.standard_normal(2)
            u = u + self.noise
        return np.clip(u, -1.0, 1.0).astype(np.float32)


def collect_maze(
    n_transitions: int = MAZE_DEFAULT_SIZE,
    seed: int = 0,
    *,
    shares: tuple[float, ...] = MAZE_SHARES,
    controller: ControllerConfig = ControllerConfig(),
    start: tuple[float, float] = DEFAULT_START,
    progress: bool = True,
) -> tuple[Transitions, dict]:
    """The maze dataset and its share statistics (``episode_goals``: the goal each episode heads to);
    ``controller``: the behaviour's spread (``MAZE_VARIANTS``); ``start``: the layout's start."""
    if n_transitions <= 0:
        raise ValueError(f"n_transitions: expected a positive count, got {n_transitions}")
    env = MultiTargetMazeEnv(start=start)
    if len(shares) != len(env.goals) or abs(sum(shares) - 1.0) > 1e-9:
        raise ValueError(f"shares: expected {len(env.goals)} shares summing to 1, got {shares}")
    root = np.random.SeedSequence(seed)
    env_ss, ctrl_ss = root.spawn(2)
    rng = np.random.default_rng(ctrl_ss)
    env.reset(seed=int(env_ss.generate_state(1)[0]))
    target = np.asarray(shares)
    counts = np.zeros(len(shares), dtype=np.int64)
    episodes: list[dict[str, np.ndarray]] = []
    returns: list[float] = []
    lengths: list[int] = []
    goals_of: list[int] = []
    reached: list[int] = []
    total = 0
    bar = tqdm(total=n_transitions, desc="maze", unit="tr", disable=not progress, leave=False)
    while total < n_transitions:
        goal = int(np.argmax(target * max(total, 1) - counts))
        obs, _ = env.reset()
        ctrl = ScriptedController(obs[:2], env.goals[goal], rng, controller)
        rows: dict[str, list] = {k: [] for k in FIELDS}
        ret, done, info = 0.0, False, {"goal": -1}
        while not done:
            action = ctrl(obs)
            qpos, qvel = env.data.qpos.copy(), env.data.qvel.copy()
            next_obs, reward, terminated, truncated, info = env.step(action)
            for k, v in zip(
                FIELDS, (obs, action, reward, terminated, truncated and not terminated, next_obs, qpos, qvel)
            ):
                rows[k].append(v)
            ret += reward
            obs = next_obs
            done = terminated or truncated or total + len(rows["rewards"]) >= n_transitions
        ep: dict[str, np.ndarray] = {k: np.asarray(v, dtype=DTYPES[k]) for k, v in rows.items()}
        if not (ep["terminals"][-1] or ep["timeouts"][-1]):
            ep["timeouts"][-1] = True  # cut by the dataset's end
        else:
            returns.append(ret)
            lengths.append(len(ep["rewards"]))
        episodes.append(ep)
        goals_of.append(goal)
        reached.append(int(info["goal"]))
        counts[goal] += len(ep["rewards"])
        total += len(ep["rewards"])
        bar.update(len(ep["rewards"]))
    bar.close()
    data = {k: np.concatenate([ep[k] for ep in episodes]) for k in FIELDS}
    n_eps = np.bincount(np.asarray(goals_of), minlength=len(shares))
    stats = {
        "goals": [list(map(float, g)) for g in DEFAULT_GOALS],
        "start": [float(x) for x in start],
        "target_shares": list(shares),
        "shares_by_transitions": (counts / counts.sum()).tolist(),
        "shares_by_trajectories": (n_eps / n_eps.sum()).tolist(),
        "trajectories": int(n_eps.sum()),
        "reached_goal_rate": float(np.mean(np.asarray(reached) == np.asarray(goals_of))),
        "controller": asdict(controller),
        "episode_goals": goals_of,
    }
    return Transitions(data=data, episode_returns=returns, episode_lengths=lengths), stats


def maze_reference_scores(episodes: int = 100, seed: int = 0) -> dict[str, float]:
    """Random-policy and best-goal (noise-free controller to the reward-4 goal) mean returns."""
    env = MultiTargetMazeEnv()
    rng = np.random.default_rng(seed)
    out: dict[str, list[float]] = {"random": [], "best_goal": []}
    for ep in range(episodes):
        for name in out:
            obs, _ = env.reset(seed=seed * 100_003 + ep)
            best = int(np.argmax(env.goal_rewards))
            ctrl = ScriptedController(obs[:2], env.goals[best], rng, noisy=False)
            ret, done = 0.0, False
            while not done:
                a = rng.uniform(-1, 1, size=2) if name == "random" else ctrl(obs)
                obs, r, term, trunc, _ = env.step(a)
                ret += r
                done = term or trunc
            out[name].append(ret)
    return {k: float(np.mean(v)) for k, v in out.items()}
