"""EvaluatorWorker as a plain class (no Ray) and the shared rollout code underneath it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from a2pr_core.checkpoint import CheckpointError, load_checkpoint
from a2pr_core.evaluation import EnvPool, monte_carlo_values, run_episodes
from services.evaluator.actors import EvaluatorWorker, WorkItem


def test_episodes_split_over_workers_equal_one_run(checkpoint: bytes) -> None:
    one = EvaluatorWorker(0, batch=16)
    a, b = EvaluatorWorker(0, batch=2), EvaluatorWorker(1, batch=3)
    for kind, sigma in (("returns", 0.0), ("noisy", 0.5)):
        whole = one.run(WorkItem("r", 5000, kind, tuple(range(7)), seed=3, noise_sigma=sigma), checkpoint).episodes
        parts = a.run(WorkItem("r", 5000, kind, (0, 2, 4, 6), seed=3, noise_sigma=sigma), checkpoint).episodes
        parts += b.run(WorkItem("r", 5000, kind, (1, 3, 5), seed=3, noise_sigma=sigma), checkpoint).episodes
        assert sorted(parts, key=lambda e: e.index) == list(whole)  # bit-identical returns and lengths
        assert [e.seed for e in whole] == [3 + 100 + i for i in range(7)]
    whole_v = one.run(WorkItem("r", 5000, "value", tuple(range(5)), seed=3), checkpoint).samples
    parts_v = a.run(WorkItem("r", 5000, "value", (3, 4), seed=3), checkpoint).samples
    parts_v += b.run(WorkItem("r", 5000, "value", (0, 1, 2), seed=3), checkpoint).samples
    assert sorted(parts_v, key=lambda s: s.index) == list(whole_v)
    assert all(math.isfinite(s.estimate) and math.isfinite(s.true_value) and s.steps > 0 for s in whole_v)


def test_worker_results_match_the_learners_inline_evaluation(checkpoint: bytes) -> None:
    policy = load_checkpoint(checkpoint).policy
    inline = run_episodes(policy, "Hopper-v5", range(5), 3, 0.0)  # what Trainer.run_evaluations calls
    worker = EvaluatorWorker(1).run(WorkItem("r", 5000, "returns", (3, 4, 0, 1, 2), seed=3), checkpoint)
    assert sorted(worker.episodes, key=lambda e: e.index) == inline
    values = monte_carlo_values(policy, "Hopper-v5", 0.99, range(3), 3)
    assert list(EvaluatorWorker(0).run(WorkItem("r", 5000, "value", (0, 1, 2), seed=3), checkpoint).samples) == values


def test_reused_environments_give_the_same_episodes(checkpoint: bytes) -> None:
    policy = load_checkpoint(checkpoint).policy
    fresh = run_episodes(policy, "Hopper-v5", range(4), 0, 0.2)
    with EnvPool() as envs:
        assert run_episodes(policy, "Hopper-v5", range(4), 0, 0.2, envs=envs) == fresh
        assert run_episodes(policy, "Hopper-v5", range(4), 0, 0.2, envs=envs) == fresh


def test_checkpoint_is_loaded_once_per_run_and_step(checkpoint: bytes) -> None:
    worker = EvaluatorWorker(0, cache_size=2)
    first = worker.run(WorkItem("r", 5000, "returns", (0,), seed=0), checkpoint)
    assert first.load_seconds > 0

    def must_not_fetch() -> bytes:
        raise AssertionError("fetched a cached checkpoint")

    again = worker.run(WorkItem("r", 5000, "returns", (1,), seed=0), must_not_fetch)
    assert again.load_seconds == 0.0 and worker.cached() == [("r", 5000)]
    worker.run(WorkItem("other", 5000, "returns", (0,), seed=0), lambda: checkpoint)
    worker.run(WorkItem("r", 10000, "returns", (0,), seed=0), checkpoint)
    assert worker.cached() == [("other", 5000), ("r", 10000)]  # least recently used dropped


def test_max_steps_cuts_rollouts_and_results_are_finite(checkpoint: bytes) -> None:
    worker = EvaluatorWorker(0)
    r = worker.run(WorkItem("r", 5000, "noisy", (0, 1), seed=0, noise_sigma=1.0, max_steps=5), checkpoint)
    assert [e.length for e in r.episodes] == [5, 5] and r.env_steps == 10
    assert all(math.isfinite(e.episode_return) for e in r.episodes)
    assert r.worker_index == 0 and r.seconds > 0


def test_value_from_dataset_states(checkpoint: bytes) -> None:
    import gymnasium as gym

    env = gym.make("Hopper-v5")
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.zeros(3))
    qpos, qvel = env.unwrapped.data.qpos.copy(), env.unwrapped.data.qvel.copy()
    env.close()
    states = {7: (qpos, qvel), 42: (qpos + 0.01, qvel)}
    r = EvaluatorWorker(0).run(WorkItem("r", 5000, "value", (7, 42), seed=0, dataset_states=states), checkpoint)
    assert [s.source for s in r.samples] == ["dataset", "dataset"] and [s.index for s in r.samples] == [7, 42]
    assert all(math.isfinite(s.estimate) and math.isfinite(s.true_value) for s in r.samples)
    assert r.samples[0].estimate != r.samples[1].estimate


def test_bad_bytes_and_bad_items_are_refused(checkpoint: bytes) -> None:
    with pytest.raises(CheckpointError):
        EvaluatorWorker(0).run(WorkItem("r", 1, "returns", (0,), seed=0), b"not a checkpoint")
    tampered = bytearray(checkpoint)
    tampered[-10] ^= 0xFF
    with pytest.raises(CheckpointError, match="checksum"):
        EvaluatorWorker(0).run(WorkItem("r", 1, "returns", (0,), seed=0), bytes(tampered))
    with pytest.raises(ValueError, match="noise_sigma"):
        WorkItem("r", 1, "noisy", (0,), seed=0, noise_sigma=0.0)
    with pytest.raises(ValueError, match="kind"):
        WorkItem("r", 1, "bogus", (0,), seed=0)
