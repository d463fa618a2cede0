"""Stacked seeds: each seed of a stack is the run one would get training that seed alone."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from a2pr_core.algos import build_algorithm
from a2pr_core.bench.learner import synthetic_dataset
from a2pr_core.checkpoint import checkpoint_bytes, list_checkpoints, load_checkpoint
from a2pr_core.config import TrainConfig, resolve_algo_config
from a2pr_core.data.dataset import ObservationNormalizer, TransitionBuffer
from a2pr_core.stacked import StackedAlgorithm, split_metrics

OBS, ACT, B, SEEDS = 11, 3, 16, (0, 1, 2)


@pytest.fixture
def float64():
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def buffer64() -> TransitionBuffer:
    """A small buffer in float64, so that rounding cannot flip an advantage indicator."""
    ds = synthetic_dataset(500, OBS, ACT)
    buf = TransitionBuffer(ds, ObservationNormalizer.from_observations(ds.observations), torch.device("cpu"))
    buf.rows = buf.rows.double()  # every field is a column view of the rows
    return buf


def make(algo: str, seed: int, overrides: dict):
    cfg = resolve_algo_config(algo, "hopper-medium", {"batch_size": B, **overrides})
    return build_algorithm(algo, cfg, OBS, ACT, 1.0, "cpu", seed)


CASES = [
    ("a2pr", {}),
    ("a2pr", {"variant": "paper", "arch": "paper"}),
    ("a2pr", {"use_epbl": False}),
    ("a2pr", {"advantage_weighted_vae": False, "use_aapc": False}),
    ("td3bc", {}),
    ("iql", {"variant": "deterministic"}),
]


@pytest.mark.parametrize(
    "algo, overrides",
    CASES,
    ids=lambda x: x if isinstance(x, str) else (",".join(f"{k}={v}" for k, v in x.items()) or "default"),
)
def test_each_stacked_seed_reproduces_its_single_seed_run(float64, algo, overrides):
    buf = buffer64()
    singles = [make(algo, s, overrides) for s in SEEDS]
    stacked = StackedAlgorithm([make(algo, s, overrides) for s in SEEDS])
    for step in range(12):
        per_seed = split_metrics(stacked.update(stacked.sample(buf)), len(SEEDS))
        for seed, alg, got in zip(SEEDS, singles, per_seed):
            want = alg.update(buf.sample(B, alg.generator))
            assert set(got) == set(want)
            for k in want:
                assert float(got[k]) == pytest.approx(float(want[k]), rel=1e-6, abs=1e-8), (
                    f"seed {seed} step {step + 1} {k}"
                )
    # The exported per-seed algorithms hold the single-seed runs' weights and Adam state.
    for alg, exported in zip(singles, stacked.export()):
        assert exported.total_it == alg.total_it
        mine, theirs = exported.train_state()[0], alg.train_state()[0]
        assert set(mine) == set(theirs)
        for k, v in theirs.items():
            if k.startswith(("net.", "opt.")):
                assert torch.allclose(mine[k], v, rtol=1e-6, atol=1e-8), k


def test_export_round_trip_and_resume_continue_the_same_runs():
    """Per-seed checkpoints of a stack load as ordinary checkpoints; a stack rebuilt from them
    continues exactly like the uninterrupted stack."""
    ds = synthetic_dataset(400, OBS, ACT)
    norm = ObservationNormalizer.from_observations(ds.observations)
    buf = TransitionBuffer(ds, norm, torch.device("cpu"))
    straight = StackedAlgorithm([make("a2pr", s, {}) for s in (3, 4)])
    for _ in range(5):
        straight.update(straight.sample(buf))
    cfg = TrainConfig(algo="a2pr", task="hopper-medium", overrides={"batch_size": B})
    blobs = [
        checkpoint_bytes(
            a, step=5, train_config=cfg, normalizer=norm, env_id="Hopper-v5", ref_min_score=0.0, ref_max_score=1.0
        )
        for a in straight.export()
    ]
    loaded = [load_checkpoint(b) for b in blobs]
    assert [c.algorithm.seed for c in loaded] == [3, 4] and all(c.step == 5 for c in loaded)
    obs = torch.as_tensor(norm.normalize(ds.observations[:8]))
    for c, a in zip(loaded, straight.algorithms):
        assert torch.equal(c.algorithm.actor(obs), a.actor(obs))
    resumed = StackedAlgorithm([c.algorithm for c in loaded])
    for _ in range(4):
        m1 = straight.update(straight.sample(buf))
        m2 = resumed.update(resumed.sample(buf))
        for k in m1:
            assert torch.equal(m1[k], m2[k]), k


def test_mismatched_seeds_are_refused():
    with pytest.raises(ValueError, match="same algorithm and config"):
        StackedAlgorithm([make("a2pr", 0, {}), make("a2pr", 1, {"w2": 2.0})])
    a = make("td3bc", 0, {})
    buf = TransitionBuffer(synthetic_dataset(100, OBS, ACT), ObservationNormalizer.identity(OBS), torch.device("cpu"))
    a.update(buf.sample(B, a.generator))
    with pytest.raises(ValueError, match="same step"):
        StackedAlgorithm([a, make("td3bc", 1, {})])
    with pytest.raises(ValueError, match="IQL's variant 'deterministic' only"):
        StackedAlgorithm([make("iql", 0, {}), make("iql", 1, {})])


def test_cli_seeds_match_single_seed_runs(tmp_path, hopper_hdf5):
    """``a2pr train --seeds 0,1`` writes, per seed, the files and losses of ``--seed N`` alone."""
    from services.cli.main import main

    common = [
        "train",
        "--algo",
        "td3bc",
        "--task",
        "hopper-random",
        "--dataset",
        str(hopper_hdf5),
        "--steps",
        "40",
        "--eval-every",
        "0",
        "--eval-episodes",
        "1",
        "--mc-states",
        "0",
        "--checkpoint-every",
        "20",
        "--log-every",
        "10",
        "--set",
        "batch_size=32",
        "--no-progress",
    ]
    assert main(common + ["--seeds", "0,1", "--out", str(tmp_path / "multi")]) == 0
    for seed in (0, 1):
        assert main(common + ["--seed", str(seed), "--out", str(tmp_path / f"single-s{seed}")]) == 0
        multi, single = tmp_path / f"multi-s{seed}", tmp_path / f"single-s{seed}"

        def losses(run):
            rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
            return [{k: v for k, v in r.items() if k != "steps_per_second"} for r in rows]

        lm, ls = losses(multi), losses(single)
        assert [r["step"] for r in lm] == [10, 20, 30, 40]
        for rm, rs in zip(lm, ls):
            assert rm == pytest.approx(rs, rel=1e-3, abs=1e-5)
        assert [s for s, _ in list_checkpoints(multi / "checkpoints")] == [20, 40]
        ck = load_checkpoint(list_checkpoints(multi / "checkpoints")[-1][1])
        assert ck.train_config["seed"] == seed and ck.step == 40
        obs = np.zeros((2, OBS), np.float32)
        ref = load_checkpoint(list_checkpoints(single / "checkpoints")[-1][1]).policy.act(obs)
        assert np.allclose(ck.policy.act(obs), ref, atol=1e-4)
