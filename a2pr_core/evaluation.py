"""Evaluation (docs/algorithm.md section 5): returns and D4RL-normalized scores, Monte-Carlo true
values against the critic's estimates, and noisy-state scores.

Several environments run side by side with one batched policy forward per step; a slot whose
episode ends takes the next episode at once, so the batch stays full until the work runs out.
Episode ``i`` of an evaluation always uses env seed ``seed + 100 + i`` (and its own noise
stream), whoever runs it, and the policy sees each observation in a fixed-shape block of
``FORWARD_ROWS`` rows (padded), because a float32 matmul's rounding depends on the batch
shape: with a fixed shape a row's action does not depend on which other episodes share the
batch. Together these make results identical however episodes are split across Ray actors,
and identical between the learner's inline evaluation and the evaluators.

Creating a MuJoCo environment costs milliseconds; callers that evaluate repeatedly pass an
``EnvPool`` to keep environments alive between calls (``reset(seed=...)`` restores everything
an episode depends on, so a reused environment gives the same episode as a new one).
"""

from __future__ import annotations

import dataclasses
import enum
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from a2pr_core.envs.tasks import make_env, normalized_score

EVAL_SEED_OFFSET = 100
# Environments stepped side by side.
DEFAULT_BATCH = 16
# Rows of every policy / critic forward during evaluation (the batch-shape invariance above).
FORWARD_ROWS = 8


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


class EvalKind(str, enum.Enum):
    """The three evaluations of docs/algorithm.md section 5; the one list of their names (the API's
    ``EVAL_KIND_<NAME>``, the evaluator's work items, the metrics' ``kind`` label)."""

    RETURNS = "returns"
    VALUE = "value"
    NOISY = "noisy"


def is_scheduled(step: int, final: bool, eval_every: int) -> bool:
    """Whether the protocol evaluates the checkpoint at ``step``: every ``eval_every`` steps
    (0: never before the end) and always the last."""
    return final or (eval_every > 0 and step % eval_every == 0)


def dataset_rows(seed: int, step: int, count: int, n_rows: int) -> list[int]:
    """The dataset rows whose states start Monte-Carlo rollouts at ``step``: ``count`` distinct
    rows of ``n_rows``, drawn from ``(seed, step)`` alone, so every evaluator draws the same."""
    if count <= 0 or n_rows <= 0:
        return []
    rng = np.random.default_rng([int(seed), int(step)])
    return [int(r) for r in rng.choice(n_rows, size=min(count, n_rows), replace=False)]


@dataclass(frozen=True)
class EvaluationPlan:
    """What the protocol evaluates at one checkpoint of a run (docs/algorithm.md section 5).

    Built by ``evaluation_plan`` from the run's ``TrainConfig``; the learner's inline
    evaluation (``a2pr_core.training``) and the Ray evaluators (``services.evaluator``) both
    follow it, so they evaluate the same kinds on the same episodes, states and rows.
    """

    step: int
    seed: int  # episode i runs on env seed seed + 100 + i
    episodes: int  # return episodes; the same count for each noise sigma
    noise_sigmas: tuple[float, ...]  # > 0 only
    mc_states: int  # initial states (env seeds seed + 100 + i) for Monte-Carlo true Q
    mc_dataset_states: int  # dataset rows (restored from qpos/qvel) for Monte-Carlo true Q
    every: int  # the run's eval_every: the schedule (``is_scheduled``)

    def due(self, final: bool) -> bool:
        """Whether the protocol evaluates this checkpoint at all: on the run's schedule, or the last."""
        return is_scheduled(self.step, final, self.every)

    def kinds(self) -> list[tuple[EvalKind, float]]:
        """(kind, noise sigma) of every result this checkpoint's evaluation produces."""
        out: list[tuple[EvalKind, float]] = []
        if self.episodes:
            out.append((EvalKind.RETURNS, 0.0))
            out += [(EvalKind.NOISY, s) for s in self.noise_sigmas]
        if self.mc_states or self.mc_dataset_states:
            out.append((EvalKind.VALUE, 0.0))
        return out

    def dataset_rows(self, n_rows: int) -> list[int]:
        """The dataset rows of this checkpoint's Monte-Carlo rollouts, of a dataset of ``n_rows``."""
        return dataset_rows(self.seed, self.step, self.mc_dataset_states, n_rows)


def evaluation_plan(config: Any, step: int) -> EvaluationPlan:
    """The plan of the checkpoint at ``step`` of a run with ``config``: a ``TrainConfig`` or
    its dict (a checkpoint's or the learner's ``train_config``; a missing key takes
    TrainConfig's default)."""
    from a2pr_core.config import TrainConfig

    if isinstance(config, Mapping):
        defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig) if f.default is not dataclasses.MISSING}
        defaults["noise_sigmas"] = ()

        def get(name: str) -> Any:
            value = config.get(name)
            return defaults[name] if value is None else value
    else:

        def get(name: str) -> Any:
            return getattr(config, name)

    return EvaluationPlan(
        step=int(step),
        seed=int(get("seed")),
        episodes=int(get("eval_episodes")),
        noise_sigmas=tuple(float(s) for s in get("noise_sigmas") if float(s) > 0),
        mc_states=int(get("mc_states")),
        mc_dataset_states=int(get("mc_dataset_states")),
        every=int(get("eval_every")),
    )


@dataclass(frozen=True)
class EvalReport:
    """One evaluation of one checkpoint. ``kind`` is an ``EvalKind`` value (``returns``, ``value``, ``noisy``);
    ``metrics`` holds the summary figures, ``details`` the per-episode or per-state lists."""

    step: int
    kind: str
    metrics: dict[str, float]
    noise_sigma: float = 0.0
    details: dict[str, list[float]] = field(default_factory=dict)


class EnvPool:
    """Environments kept alive between evaluations, by env id. Not thread-safe: one per
    evaluating thread (an evaluator actor owns one)."""

    def __init__(self) -> None:
        self._envs: dict[str, list[Any]] = {}

    def get(self, env_id: str, n: int) -> list[Any]:
        """``n`` environments of ``env_id`` (created on first use, then reused)."""
        envs = self._envs.setdefault(env_id, [])
        while len(envs) < n:
            envs.append(make_env(env_id))
        return envs[:n]

    def close(self) -> None:
        for envs in self._envs.values():
            for env in envs:
                env.close()
        self._envs.clear()

    def __enter__(self) -> EnvPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _blocked(fn: Callable[..., np.ndarray], *arrays: np.ndarray) -> np.ndarray:
    """``fn`` applied to the rows of ``arrays`` in zero-padded blocks of ``FORWARD_ROWS``."""
    n = len(arrays[0])
    out = []
    for start in range(0, n, FORWARD_ROWS):
        parts = [a[start : start + FORWARD_ROWS] for a in arrays]
        m = len(parts[0])
        if m < FORWARD_ROWS:
            parts = [np.concatenate([p, np.zeros((FORWARD_ROWS - m, *p.shape[1:]), p.dtype)]) for p in parts]
        out.append(np.asarray(fn(*parts))[:m])
    return np.concatenate(out)


class _Rollout:
    """One running episode in a slot."""

    __slots__ = ("job", "env", "seed", "rng", "total", "discount", "length", "traj", "estimate")

    def __init__(self, job: int, env: Any, seed: int) -> None:
        self.job = job
        self.env = env
        self.seed = seed
        self.rng: np.random.Generator | None = None
        self.total = 0.0
        self.discount = 1.0
        self.length = 0
        self.traj: list[tuple[float, float]] = []
        self.estimate = float("nan")


def _unchanged(ro: _Rollout, o: np.ndarray) -> np.ndarray:
    return o


def _roll(
    policy: Actor,
    envs: list[Any],
    jobs: Sequence[int],
    start: Callable[[_Rollout], np.ndarray],
    seen: Callable[[_Rollout, np.ndarray], np.ndarray],
    gamma: float,
    max_steps: int | None,
    on_first_action: Callable[[list[_Rollout], np.ndarray, np.ndarray], None] | None = None,
    record_xy: bool = False,
) -> list[_Rollout]:
    """Run ``jobs`` over the slots ``envs``; a freed slot starts the next job at once."""
    pending = deque(jobs)
    slots: list[_Rollout | None] = [None] * len(envs)
    obs = np.zeros((len(envs), 0), np.float32)
    done: list[_Rollout] = []
    fresh: list[int] = []

    def fill(k: int) -> None:
        nonlocal obs
        if not pending:
            slots[k] = None
            return
        ro = _Rollout(pending.popleft(), envs[k], 0)
        o = np.asarray(start(ro), dtype=np.float32)
        if obs.shape[1] != o.shape[0]:
            obs = np.zeros((len(envs), o.shape[0]), np.float32)
        obs[k] = o
        slots[k] = ro
        fresh.append(k)

    for k in range(len(envs)):
        fill(k)
    while True:
        active = [k for k in range(len(envs)) if slots[k] is not None]
        if not active:
            break
        if seen is _unchanged:
            rows = obs[active] if len(active) < len(envs) else obs
        else:
            rows = np.stack([seen(slot, obs[k]) for k in active if (slot := slots[k]) is not None])
        actions = _blocked(policy.act, rows)
        if on_first_action is not None and fresh:
            pos = {k: j for j, k in enumerate(active)}
            firsts = [pos[k] for k in fresh]
            started = [slot for k in fresh if (slot := slots[k]) is not None]  # every fresh slot holds a rollout
            on_first_action(started, rows[firsts], actions[firsts])
        fresh = []
        for j, k in enumerate(active):
            ro = slots[k]
            assert ro is not None
            if record_xy:
                ro.traj.append((float(obs[k][0]), float(obs[k][1])))
            o, r, terminated, truncated, _ = ro.env.step(actions[j])
            obs[k] = o
            ro.total += ro.discount * float(r)
            ro.discount *= gamma
            ro.length += 1
            if terminated or truncated or (max_steps is not None and ro.length >= max_steps):
                if record_xy:
                    ro.traj.append((float(o[0]), float(o[1])))
                done.append(ro)
                fill(k)
    order = {job: n for n, job in enumerate(jobs)}
    return sorted(done, key=lambda ro: order[ro.job])


def run_episodes(
    policy: Actor,
    env_id: str,
    episode_indices: Sequence[int],
    seed: int,
    noise_sigma: float = 0.0,
    batch: int = DEFAULT_BATCH,
    max_steps: int | None = None,
    record_xy: bool = False,
    envs: EnvPool | None = None,
) -> list[EpisodeResult]:
    """Run the given episodes (env seed ``seed + 100 + index``) with the deterministic policy,
    ``batch`` environments side by side (``envs``: reuse that pool's environments).

    ``noise_sigma > 0`` adds ``N(0, sigma^2)`` to every observation the policy sees (the env
    itself is unchanged), drawn from a stream seeded by the episode's seed.
    """
    indices = list(episode_indices)
    if not indices:
        return []

    def start(ro: _Rollout) -> np.ndarray:
        ro.seed = seed + EVAL_SEED_OFFSET + ro.job
        ro.rng = np.random.default_rng([ro.seed, 1])
        return ro.env.reset(seed=ro.seed)[0]

    def noisy(ro: _Rollout, o: np.ndarray) -> np.ndarray:
        assert ro.rng is not None
        return o + np.asarray(ro.rng.normal(0.0, noise_sigma, size=o.shape[0]), dtype=np.float32)

    seen = noisy if noise_sigma > 0 else _unchanged

    pool = envs or EnvPool()
    try:
        done = _roll(
            policy,
            pool.get(env_id, min(batch, len(indices))),
            indices,
            start,
            seen,
            1.0,
            max_steps,
            record_xy=record_xy,
        )
    finally:
        if envs is None:
            pool.close()
    return [EpisodeResult(ro.job, ro.seed, float(ro.total), ro.length, tuple(ro.traj)) for ro in done]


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
        kind=(EvalKind.NOISY if noise_sigma > 0 else EvalKind.RETURNS).value,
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
    envs: EnvPool | None = None,
) -> EvalReport:
    """``episodes`` deterministic episodes -> returns (or noisy, if sigma > 0) report."""
    results = run_episodes(policy, env_id, range(episodes), seed, noise_sigma, envs=envs)
    return returns_report(step, results, ref_min_score, ref_max_score, noise_sigma)


@dataclass(frozen=True)
class ValueSample:
    """The critic's estimate Q(s, pi(s)) and the Monte-Carlo true value from one start state."""

    index: int
    source: str  # "initial" or "dataset"
    estimate: float
    true_value: float
    steps: int


#: qpos or qvel by dataset row: the whole dataset's array, or a mapping of the rows wanted (an evaluator's work item).
RowStates = np.ndarray | Mapping[int, np.ndarray]


def monte_carlo_values(
    policy: ValueActor,
    env_id: str,
    gamma: float,
    state_indices: Sequence[int],
    seed: int,
    dataset_states: tuple[RowStates, RowStates] | None = None,
    batch: int = DEFAULT_BATCH,
    max_steps: int | None = None,
    envs: EnvPool | None = None,
) -> list[ValueSample]:
    """For each start state: the critic's ``Q1(s, pi(s))`` and the discounted return of the
    rollout that follows pi from s (same gamma). Start states are drawn from the env's
    initial-state distribution (seed ``seed + 100 + index``) or, with ``dataset_states =
    (qpos, qvel)``, restored from dataset row ``index`` through MuJoCo's ``set_state``."""
    indices = list(state_indices)
    if not indices:
        return []

    def start(ro: _Rollout) -> np.ndarray:
        ro.seed = seed + EVAL_SEED_OFFSET + ro.job
        o, _ = ro.env.reset(seed=ro.seed)
        if dataset_states is not None:
            qpos, qvel = dataset_states
            ro.env.unwrapped.set_state(qpos[ro.job], qvel[ro.job])
            o = ro.env.unwrapped._get_obs()
        return o

    def first(started: list[_Rollout], rows: np.ndarray, actions: np.ndarray) -> None:
        estimates = _blocked(policy.q_value, rows, actions)
        for ro, q in zip(started, estimates):
            ro.estimate = float(q)

    pool = envs or EnvPool()
    try:
        done = _roll(
            policy,
            pool.get(env_id, min(batch, len(indices))),
            indices,
            start,
            _unchanged,
            gamma,
            max_steps,
            on_first_action=first,
        )
    finally:
        if envs is None:
            pool.close()
    source = "dataset" if dataset_states is not None else "initial"
    return [ValueSample(ro.job, source, ro.estimate, float(ro.total), ro.length) for ro in done]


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
        kind=EvalKind.VALUE.value,
        metrics=metrics,
        details={
            "estimates": est.tolist(),
            "true_values": true.tolist(),
            "is_dataset_state": [float(s.source == "dataset") for s in samples],
        },
    )
