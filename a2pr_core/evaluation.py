"""Evaluation (ALGORITHM.md section 5): returns and D4RL-normalized scores, Monte-Carlo true
values against the critic's estimates, and noisy-state scores.

Several environments run side by side with one batched policy forward per step. Episode ``i``
of an evaluation always uses env seed ``seed + 100 + i`` (and its own noise stream), whoever
runs it, so results do not depend on how episodes are split across Ray actors.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from a2pr_core.envs.tasks import make_env, normalized_score

EVAL_SEED_OFFSET = 100
DEFAULT_BATCH = 32


class Actor(Protocol):
    def act(self, obs: np.ndarray) -> np.ndarray: ...


class ValueActor(Actor, Protocol):
    def q_value(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class EpisodeResult:
    index: int
    seed: int
    episode_return: float
    length: int
    # Positions of the agent (x, y) where the env exposes them (the maze); else empty.
    trajectory: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class EvalReport:
    """One evaluation of one checkpoint. ``kind`` is ``returns``, ``value`` or ``noisy``;
    ``metrics`` holds the summary figures, ``details`` the per-episode or per-state lists."""

    step: int
    kind: str
    metrics: dict[str, float]
    noise_sigma: float = 0.0
    details: dict[str, list[float]] = field(default_factory=dict)


def run_episodes(
    policy: Actor,
    env_id: str,
    episode_indices: Sequence[int],
    seed: int,
    noise_sigma: float = 0.0,
    batch: int = DEFAULT_BATCH,
    max_steps: int | None = None,
    record_xy: bool = False,
) -> list[EpisodeResult]:
    """Run the given episodes (env seed ``seed + 100 + index``) with the deterministic policy.

    ``noise_sigma > 0`` adds ``N(0, sigma^2)`` to every observation the policy sees (the env
    itself is unchanged), drawn from a stream seeded by the episode's seed.
    """
    results: list[EpisodeResult] = []
    indices = list(episode_indices)
    for start in range(0, len(indices), batch):
        chunk = indices[start : start + batch]
        envs = [make_env(env_id) for _ in chunk]
        try:
            results.extend(_run_chunk(policy, envs, chunk, seed, noise_sigma, max_steps, record_xy))
        finally:
            for env in envs:
                env.close()
    return results


def _run_chunk(
    policy: Actor,
    envs: list[Any],
    chunk: list[int],
    seed: int,
    noise_sigma: float,
    max_steps: int | None,
    record_xy: bool,
) -> list[EpisodeResult]:
    seeds = [seed + EVAL_SEED_OFFSET + i for i in chunk]
    obs = np.stack([env.reset(seed=s)[0] for env, s in zip(envs, seeds)]).astype(np.float32)
    noise_rngs = [np.random.default_rng([s, 1]) for s in seeds]
    n = len(envs)
    returns = np.zeros(n)
    lengths = np.zeros(n, dtype=int)
    active = np.ones(n, dtype=bool)
    trajs: list[list[tuple[float, float]]] = [[] for _ in range(n)]
    while active.any():
        idx = np.flatnonzero(active)
        seen = obs[idx]
        if noise_sigma > 0:
            seen = seen + np.stack([noise_rngs[i].normal(0.0, noise_sigma, size=seen.shape[1]) for i in idx]).astype(np.float32)
        actions = policy.act(seen)
        for j, i in enumerate(idx):
            if record_xy:
                trajs[i].append((float(obs[i][0]), float(obs[i][1])))
            o, r, terminated, truncated, _ = envs[i].step(actions[j])
            obs[i] = o
            returns[i] += float(r)
            lengths[i] += 1
            if terminated or truncated or (max_steps is not None and lengths[i] >= max_steps):
                active[i] = False
                if record_xy:
                    trajs[i].append((float(o[0]), float(o[1])))
    return [
        EpisodeResult(chunk[k], seeds[k], float(returns[k]), int(lengths[k]), tuple(trajs[k]))
        for k in range(n)
    ]


def returns_report(
    step: int,
    episodes: Sequence[EpisodeResult],
    ref_min_score: float,
    ref_max_score: float,
    noise_sigma: float = 0.0,
) -> EvalReport:
    """Summarize episodes: mean/std return and mean D4RL-normalized score."""
    rets = np.array([e.episode_return for e in episodes], dtype=np.float64)
    scores = [normalized_score(r, ref_min_score, ref_max_score) for r in rets]
    metrics = {
        "mean_return": float(rets.mean()) if len(rets) else float("nan"),
        "std_return": float(rets.std()) if len(rets) else float("nan"),
        "normalized_score": float(np.mean(scores)) if scores else float("nan"),
        "episodes": float(len(rets)),
        "mean_length": float(np.mean([e.length for e in episodes])) if episodes else float("nan"),
    }
    return EvalReport(
        step=step,
        kind="noisy" if noise_sigma > 0 else "returns",
        metrics=metrics,
        noise_sigma=float(noise_sigma),
        details={"returns": rets.tolist(), "normalized_scores": scores},
    )


def evaluate_returns(
    policy: Actor,
    env_id: str,
    episodes: int,
    seed: int,
    ref_min_score: float,
    ref_max_score: float,
    step: int = 0,
    noise_sigma: float = 0.0,
) -> EvalReport:
    """``episodes`` deterministic episodes -> returns (or noisy, if sigma > 0) report."""
    results = run_episodes(policy, env_id, range(episodes), seed, noise_sigma)
    return returns_report(step, results, ref_min_score, ref_max_score, noise_sigma)


@dataclass(frozen=True)
class ValueSample:
    """The critic's estimate Q(s, pi(s)) and the Monte-Carlo true value from one start state."""

    index: int
    source: str  # "initial" or "dataset"
    estimate: float
    true_value: float
    steps: int


def monte_carlo_values(
    policy: ValueActor,
    env_id: str,
    gamma: float,
    state_indices: Sequence[int],
    seed: int,
    dataset_states: tuple[np.ndarray, np.ndarray] | None = None,
    batch: int = DEFAULT_BATCH,
    max_steps: int | None = None,
) -> list[ValueSample]:
    """For each start state: the critic's ``Q1(s, pi(s))`` and the discounted return of the
    rollout that follows pi from s (same gamma). Start states are drawn from the env's
    initial-state distribution (seed ``seed + 100 + index``) or, with ``dataset_states =
    (qpos, qvel)``, restored from dataset row ``index`` through MuJoCo's ``set_state``."""
    out: list[ValueSample] = []
    indices = list(state_indices)
    for start in range(0, len(indices), batch):
        chunk = indices[start : start + batch]
        envs = [make_env(env_id) for _ in chunk]
        try:
            obs_list = []
            for env, i in zip(envs, chunk):
                o, _ = env.reset(seed=seed + EVAL_SEED_OFFSET + i)
                if dataset_states is not None:
                    qpos, qvel = dataset_states
                    env.unwrapped.set_state(qpos[i], qvel[i])
                    o = env.unwrapped._get_obs()
                obs_list.append(o)
            obs = np.stack(obs_list).astype(np.float32)
            first_actions = policy.act(obs)
            estimates = policy.q_value(obs, first_actions)
            n = len(envs)
            disc_return = np.zeros(n)
            discount = np.ones(n)
            steps = np.zeros(n, dtype=int)
            active = np.ones(n, dtype=bool)
            actions = first_actions
            while active.any():
                idx = np.flatnonzero(active)
                for j, i in enumerate(idx):
                    o, r, terminated, truncated, _ = envs[i].step(actions[j])
                    obs[i] = o
                    disc_return[i] += discount[i] * float(r)
                    discount[i] *= gamma
                    steps[i] += 1
                    if terminated or truncated or (max_steps is not None and steps[i] >= max_steps):
                        active[i] = False
                idx = np.flatnonzero(active)
                if len(idx):
                    actions = policy.act(obs[idx])
            source = "dataset" if dataset_states is not None else "initial"
            out.extend(
                ValueSample(chunk[k], source, float(estimates[k]), float(disc_return[k]), int(steps[k]))
                for k in range(n)
            )
        finally:
            for env in envs:
                env.close()
    return out


def value_report(step: int, samples: Sequence[ValueSample]) -> EvalReport:
    """Summarize value samples: mean estimate, mean true value, mean (and mean absolute) error
    ``estimate - true``."""
    est = np.array([s.estimate for s in samples])
    true = np.array([s.true_value for s in samples])
    err = est - true
    nan = float("nan")
    metrics = {
        "q_estimate_mean": float(est.mean()) if len(est) else nan,
        "mc_true_mean": float(true.mean()) if len(true) else nan,
        "value_error_mean": float(err.mean()) if len(err) else nan,
        "value_abs_error_mean": float(np.abs(err).mean()) if len(err) else nan,
        "states": float(len(samples)),
    }
    return EvalReport(
        step=step,
        kind="value",
        metrics=metrics,
        details={"estimates": est.tolist(), "true_values": true.tolist(), "is_dataset_state": [float(s.source == "dataset") for s in samples]},
    )
