"""The zoo's SB3-free actor and the shipped manifests."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from a2pr_core.data.factory import zoo, zoo_training
from a2pr_core.data.factory.collect import evaluate
from a2pr_core.data.factory.policies import SACPolicy, UniformPolicy, load_sac_actor
from a2pr_core.envs.tasks import make_env


def trained_envs() -> list[str]:
    return [row["env"] for row in zoo.list_zoo() if row["trained"]]


needs_hopper_zoo = pytest.mark.skipif(
    "hopper" not in trained_envs(), reason="the shipped hopper zoo is missing (a2pr zoo train hopper)"
)


def test_actor_mirrors_sb3(tmp_path: Path) -> None:
    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", "Pendulum-v1", device="cpu", seed=0, learning_starts=0)
    path = tmp_path / "actor.safetensors"
    save_file({k: v.contiguous() for k, v in model.actor.state_dict().items()}, str(path))
    actor = load_sac_actor(path)
    low, high = model.action_space.low.astype(np.float64), model.action_space.high.astype(np.float64)
    policy = SACPolicy(actor, low, high)
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    expected, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(policy(obs, np.random.default_rng(0)), expected, atol=1e-5)
    with torch.no_grad():
        mean, log_std = actor(torch.as_tensor(obs))
        sb3_mean, sb3_log_std, _ = model.actor.get_action_dist_params(torch.as_tensor(obs))
    torch.testing.assert_close(mean, sb3_mean)
    torch.testing.assert_close(log_std, sb3_log_std)


def test_stochastic_policy_draws_its_noise_from_the_generator(tmp_path: Path) -> None:
    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", "Pendulum-v1", device="cpu", seed=0)
    path = tmp_path / "actor.safetensors"
    save_file({k: v.contiguous() for k, v in model.actor.state_dict().items()}, str(path))
    policy = SACPolicy(load_sac_actor(path), np.array([-2.0]), np.array([2.0]), stochastic=True)
    obs = np.zeros((4, 3), np.float32)
    a, b = policy(obs, np.random.default_rng(1)), policy(obs, np.random.default_rng(1))
    np.testing.assert_array_equal(a, b)
    assert np.all(np.abs(a) <= 2.0) and not np.allclose(a, policy(obs, np.random.default_rng(2)))


def test_evaluate_is_deterministic_and_counts_episodes() -> None:
    def env_fn():
        return make_env("Hopper-v5")

    policy = UniformPolicy(-np.ones(3), np.ones(3))
    a = evaluate(env_fn, policy, 7, seed=0, num_envs=3)
    b = evaluate(env_fn, policy, 7, seed=0, num_envs=3)
    assert a.shape == (7,) and np.array_equal(a, b)


def test_unknown_zoo_env() -> None:
    with pytest.raises(ValueError, match="hopper"):
        zoo.load_manifest("humanoid")


@pytest.mark.parametrize("env", trained_envs() or ["<none trained>"])
def test_shipped_manifest_is_consistent(env: str) -> None:
    if env == "<none trained>":
        pytest.skip("no zoo trained yet")
    m = zoo.load_manifest(env)
    d = zoo.ZOO_ROOT / env
    for name, digest in m["sha256"].items():
        assert hashlib.sha256((d / name).read_bytes()).hexdigest() == digest
    assert m["expert"]["episodes"] == 100 and m["medium"]["episodes"] == 100
    assert m["expert"]["return_mean"] > m["medium"]["return_mean"] > m["random"]["return_mean"]
    assert m["medium"]["step"] < m["expert"]["step"]
    assert m["commands"] and m["commands"][0].startswith("a2pr zoo train")
    assert m["medium"]["file"] in m["sha256"] and m["expert"]["file"] in m["sha256"]
    if "medium_replay" in m:  # lean trainer: the literal replay up to medium
        assert m["medium_replay"]["rows"] == m["medium"]["step"]
        assert m["medium_replay"]["file"] in m["sha256"]
        return
    assert m["medium"]["file"] in m["medium_replay_chain"]["files"]
    assert all(f in m["sha256"] for f in m["medium_replay_chain"]["files"])
    chain = zoo.replay_chain(env)
    assert chain[0][0] == "random" and len(chain) == 1 + len(m["medium_replay_chain"]["files"])


@pytest.mark.slow
def test_train_resumes_and_ships_a_manifest(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A tiny real SAC run (about 20 s): interrupted at 1000 steps, resumed to 1500."""
    monkeypatch.setenv("A2PR_ZOO_WORK_DIR", str(tmp_path / "work"))
    monkeypatch.setitem(zoo_training.SAC_HYPERPARAMETERS, "learning_starts", 300)
    out = tmp_path / "zoo"
    kwargs = dict(snapshot_every=500, progress=False, eval_episodes=2, out_root=out)
    zoo_training.train("hopper", steps=1000, **kwargs)
    zoo_training.train("hopper", steps=1500, resume=True, **kwargs)
    m = zoo.load_manifest("hopper", out)
    assert [s["step"] for s in m["snapshots"]] == [500, 1000, 1500]
    assert m["commands"] == ["a2pr zoo train hopper --steps 1000", "a2pr zoo train hopper --steps 1500"]
    assert zoo.zoo_policy("hopper", "expert", stochastic=False, root=out) is not None


def test_finalize_picks_medium_by_the_return_its_dataset_will_have(tmp_path: Path, monkeypatch) -> None:
    """Expert by the deterministic actor (the targets' protocol); medium by the sampled return
    (SAC's noise, as the datasets are collected) closest to a third of the expert's sampled
    return. The first hopper pick went by the deterministic return (1056 at 275k steps) and its
    dataset returned 2332 (normalized 72 instead of ~33)."""
    import json

    deterministic = {1000: 100.0, 2000: 340.0, 3000: 900.0}
    with_noise = {1000: 310.0, 2000: 650.0, 3000: 900.0}
    calls: list[tuple[int, bool]] = []

    def fake_eval(env_id, weights, step, episodes, *, sampled=False):  # type: ignore[no-untyped-def]
        calls.append((step, sampled))
        return zoo_training._Scored(step, weights.name, (with_noise if sampled else deterministic)[step], 1.0)

    run = tmp_path / "run"
    (run / "snapshots").mkdir(parents=True)
    snaps = []
    for step in deterministic:
        name = f"step_{step:07d}.safetensors"
        (run / "snapshots" / name).write_bytes(f"weights {step}".encode())
        snaps.append({"step": step, "file": name, "eval_episodes": 2, "return_mean": deterministic[step]})
    state = {
        "trainer": "sb3",
        "seed": 0,
        "snapshot_every": 1000,
        "train_seconds": 1.0,
        "commands": ["a2pr zoo train hopper --steps 3000"],
        "hyperparameters": {"learning_starts": 500},
        "snapshots": snaps,
    }
    (run / "evals.json").write_text(json.dumps(state))
    monkeypatch.setattr(zoo_training, "_eval100", fake_eval)
    zoo_training.finalize("hopper", run_dir=run, out_root=tmp_path / "zoo", episodes=3, candidates=2)
    m = zoo.load_manifest("hopper", tmp_path / "zoo")
    assert m["expert"]["step"] == 3000 and m["expert"]["sampled_return_mean"] == 900.0
    assert m["medium"]["target"] == 300.0
    # By the deterministic return (340 nearest 300) it would be step 2000; its dataset would return 650.
    assert m["medium"]["step"] == 1000
    assert (m["medium"]["return_mean"], m["medium"]["sampled_return_mean"]) == (100.0, 310.0)
    assert (1000, True) in calls and (2000, True) in calls  # every snapshot before expert screened, sampled
