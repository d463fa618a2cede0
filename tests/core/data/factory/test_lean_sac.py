"""Lean SAC: deterministic for a seed, resumable bit for bit, its replay rebuilt from actions."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from a2pr_core.data.factory import catalog, pins, zoo, zoo_training
from a2pr_core.data.factory.lean_sac import (
    LeanSAC,
    LeanSACConfig,
    StackedTwinQ,
    episode_seed,
    load_buffer,
    rebuild_replay,
    sample_action,
)
from a2pr_core.data.factory.policies import SACActor

TINY = LeanSACConfig(learning_starts=150, batch_size=32, hidden=(32, 32))


def _state(run: LeanSAC) -> dict[str, torch.Tensor]:
    out = {f"actor.{k}": v for k, v in run.actor.state_dict().items()}
    out |= {f"critic.{k}": v for k, v in run.critic.state_dict().items()}
    out |= {f"target.{k}": v for k, v in run.critic_target.state_dict().items()}
    out["log_alpha"] = run.log_alpha.detach()
    return out


def _assert_same_run(a: LeanSAC, b: LeanSAC) -> None:
    sa, sb = _state(a), _state(b)
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
    assert a.step == b.step and a.episode == b.episode and a.buffer.n == b.buffer.n
    for k in a.buffer.data:
        assert np.array_equal(a.buffer.rows(0, a.buffer.n)[k], b.buffer.rows(0, b.buffer.n)[k]), k
    assert a.buffer.episode_starts == b.buffer.episode_starts
    assert a.episode_returns == b.episode_returns
    assert np.array_equal(a.obs, b.obs)
    assert a.rng.bit_generator.state == b.rng.bit_generator.state
    assert torch.equal(a.generator.get_state(), b.generator.get_state())


def test_stacked_critics_are_independent_mlps() -> None:
    torch.manual_seed(0)
    q = StackedTwinQ(5, (7, 6))
    x = torch.randn(4, 5)
    out = q(x)
    assert out.shape == (2, 4, 1)
    for i in range(2):  # critic i by hand: relu(x W0 + b0) ... with its own slice of the weights
        h = x
        for j, (w, b) in enumerate(zip(q.weights, q.biases)):
            h = h @ w[i] + b[i]
            if j < len(q.weights) - 1:
                h = torch.relu(h)
        torch.testing.assert_close(out[i], h)
    # detach_weights: the gradient reaches the input only
    x.requires_grad_(True)
    q(x, detach_weights=True).sum().backward()
    assert x.grad is not None and all(w.grad is None for w in q.weights)


def test_log_prob_matches_torch_distributions() -> None:
    torch.manual_seed(0)
    actor = SACActor(3, 2, (8,))
    obs, eps = torch.randn(5, 3), torch.randn(5, 2)
    action, log_prob = sample_action(actor, obs, eps)
    mean, log_std = actor(obs)
    u = mean + log_std.exp() * eps
    base = torch.distributions.Normal(mean, log_std.exp()).log_prob(u).sum(1, keepdim=True)
    # SB3's squashing correction, epsilon 1e-6 included (test_lean_sac_reference checks it step for step)
    expected = base - torch.log(1 - torch.tanh(u) ** 2 + 1e-6).sum(1, keepdim=True)
    torch.testing.assert_close(action, torch.tanh(u))
    torch.testing.assert_close(log_prob, expected, rtol=1e-5, atol=1e-5)


def test_same_seed_same_run_and_resume_is_bit_for_bit(tmp_path: Path) -> None:
    straight = LeanSAC("Hopper-v5", TINY, seed=3)
    straight.run(400)
    again = LeanSAC("Hopper-v5", TINY, seed=3)
    again.run(230)  # mid-episode and after learning started
    again.save(tmp_path / "ckpt", tmp_path / "buffer")
    again.run(300)
    again.save(tmp_path / "ckpt", tmp_path / "buffer")  # a second chunk, a second checkpoint
    del again
    resumed, _ = LeanSAC.load(tmp_path / "ckpt", tmp_path / "buffer")
    assert resumed.step == 300
    resumed.run(400)
    _assert_same_run(straight, resumed)
    other = LeanSAC("Hopper-v5", TINY, seed=4)
    other.run(200)
    assert not torch.equal(other.actor.mu.weight, straight.actor.mu.weight)


def test_interrupted_checkpoint_leaves_the_previous_one(tmp_path: Path) -> None:
    run = LeanSAC("Hopper-v5", TINY, seed=0)
    run.run(160)
    run.save(tmp_path / "ckpt", tmp_path / "buffer")
    run.run(200)
    # A crash after the buffer chunk was written but before the checkpoint pointer moved.
    rows = run.buffer.rows(160, 200)
    with open(tmp_path / "buffer" / "rows_00000160_00000200.npz", "wb") as fh:
        np.savez(fh, **rows)
    resumed, _ = LeanSAC.load(tmp_path / "ckpt", tmp_path / "buffer")
    assert resumed.step == 160 and resumed.buffer.n == 160
    assert not (tmp_path / "buffer" / "rows_00000160_00000200.npz").exists()


def test_replay_is_rebuilt_bit_for_bit_from_actions_and_reset_seeds(tmp_path: Path) -> None:
    run = LeanSAC("Hopper-v5", LeanSACConfig(learning_starts=550, batch_size=32, hidden=(32, 32)), seed=1)
    run.run(700)  # random warm-up actions, then the policy's
    run.save(tmp_path / "ckpt", tmp_path / "buffer")
    saved = load_buffer(tmp_path / "buffer")
    n = 650  # cut inside an episode, as a replay up to medium is
    starts = np.asarray([s for s in run.buffer.episode_starts if s < n])
    seeds = np.asarray([episode_seed(1, k) for k in range(len(starts))], np.uint64)
    rebuilt = rebuild_replay("Hopper-v5", saved["actions"][:n], starts, seeds)
    for key in ("observations", "next_observations"):
        assert np.array_equal(rebuilt[key], saved[key][:n]), key
    assert np.array_equal(rebuilt["rewards"], saved["rewards"][:n, 0])
    assert np.array_equal(rebuilt["terminals"], saved["terminals"][:n, 0].astype(bool))
    assert rebuilt["timeouts"][-1] or rebuilt["terminals"][-1]
    assert len(starts) > 3  # several episodes (random warm-up actions fall over fast)
    with pytest.raises(ValueError, match="episode"):
        rebuild_replay("Hopper-v5", saved["actions"][:n], starts[:1], seeds[:1])


def test_train_lean_resumes_and_ships(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The zoo entry point: interrupted at 200 steps, resumed to 400, equal to a 400-step run."""
    kwargs = {"snapshot_every": 100, "eval_episodes": 2, "progress": False, "config": TINY}
    first = zoo_training.train_lean("hopper", steps=200, run_dir=tmp_path / "a", ship=False, **kwargs)
    with pytest.raises(ValueError, match="--resume"):
        zoo_training.train_lean("hopper", steps=400, run_dir=first, ship=False, **kwargs)
    zoo_training.train_lean("hopper", steps=400, run_dir=first, resume=True, ship=False, **kwargs)
    zoo_training.finalize("hopper", run_dir=first, out_root=tmp_path / "zoo", episodes=5)
    zoo_training.train_lean("hopper", steps=400, run_dir=tmp_path / "b", ship=False, **kwargs)
    a = json.loads((tmp_path / "a" / "evals.json").read_text())
    b = json.loads((tmp_path / "b" / "evals.json").read_text())
    assert [s["step"] for s in a["snapshots"]] == [100, 200, 300, 400]
    assert [s["return_mean"] for s in a["snapshots"]] == [s["return_mean"] for s in b["snapshots"]]
    for name in ("step_0000400.safetensors", "step_0000300.safetensors"):
        assert (tmp_path / "a" / "snapshots" / name).read_bytes() == (tmp_path / "b" / "snapshots" / name).read_bytes()
    m = zoo.load_manifest("hopper", tmp_path / "zoo")
    assert m["trainer"] == "lean" and m["expert"]["episodes"] == 5
    assert zoo.zoo_policy("hopper", "expert", stochastic=False, root=tmp_path / "zoo") is not None

    # The medium-replay dataset of that zoo is the run's literal buffer up to medium, bit for bit.
    monkeypatch.setattr(zoo, "ZOO_ROOT", tmp_path / "zoo")
    rows = m["medium_replay"]["rows"]
    assert rows == m["medium"]["step"] and catalog.dataset_info("hopper-medium-replay").default_size == rows
    path = catalog.make_dataset("hopper-medium-replay", data_dir=tmp_path / "data", progress=False)
    data = catalog.read_hdf5(path)
    buffer = load_buffer(first / "buffer", rows)
    assert np.array_equal(data["observations"], buffer["observations"])
    assert np.array_equal(data["next_observations"], buffer["next_observations"])
    assert np.array_equal(data["actions"], buffer["actions"])
    assert np.array_equal(data["rewards"], buffer["rewards"][:, 0])
    assert np.array_equal(data["terminals"], buffer["terminals"][:, 0].astype(bool))
    meta = catalog.read_metadata(path)
    assert meta["size"] == rows and meta["episode_returns"]["count"] >= 1
    with pytest.raises(ValueError, match="size"):
        catalog.make_dataset("hopper-medium-replay", size=rows + 1, data_dir=tmp_path / "data", progress=False)
    medium = catalog.make_dataset("hopper-medium", size=300, data_dir=tmp_path / "data", progress=False)
    assert catalog.read_metadata(medium)["zoo"]["medium"]["step"] == m["medium"]["step"]

    # Every dataset of that zoo, recorded, then made again in an empty data dir: the same arrays.
    recorded = pins.rebuild_datasets(["hopper"], size=250, data_dir=tmp_path / "d1", record=True)
    assert len(recorded) == len(catalog.KINDS)
    assert json.loads((tmp_path / "zoo" / "hopper" / pins.DATASETS_FILE).read_text())["datasets"]
    again = pins.rebuild_datasets(["hopper"], size=250, data_dir=tmp_path / "d2")
    assert [r["sha256"] for r in again] == [r["sha256"] for r in recorded]
    assert all(r["match"] for r in again)
    digests = tmp_path / "zoo" / "hopper" / pins.DATASETS_FILE
    tampered = json.loads(digests.read_text())
    tampered["datasets"]["hopper-random-n250"]["sha256"] = "0" * 64
    digests.write_text(json.dumps(tampered))
    assert [
        r["name"] for r in pins.rebuild_datasets(["hopper"], size=250, data_dir=tmp_path / "d2") if not r["match"]
    ] == ["hopper-random-n250"]


def test_a_run_trained_by_another_process_is_refused(tmp_path: Path) -> None:
    import fcntl

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    with open(run_dir / "run.lock", "a") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # what a training process holds
        with pytest.raises(ValueError, match="another process"):
            zoo_training.train_lean(
                "hopper",
                steps=100,
                snapshot_every=100,
                run_dir=run_dir,
                resume=True,
                progress=False,
                ship=False,
                config=TINY,
            )
