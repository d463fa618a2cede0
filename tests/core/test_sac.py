"""A2PR on SAC: the tanh-Gaussian log-probability, training steps, checkpoint round trip."""

import numpy as np
import pytest
import torch
from torch.distributions import Normal, TanhTransform, TransformedDistribution

from a2pr_core.algos import build_algorithm
from a2pr_core.algos.sac import GaussianActor
from a2pr_core.config import ConfigError, resolve_algo_config
from a2pr_core.data import load_dataset
from a2pr_core.config import TrainConfig
from a2pr_core.checkpoint import load_checkpoint
from a2pr_core.training import Trainer


def test_log_prob_matches_torch_distributions():
    torch.manual_seed(0)
    actor = GaussianActor(4, 2, (16,), 1.0)
    obs, eps = torch.randn(8, 4), torch.randn(8, 2)
    action, logp = actor.sample(obs, eps)
    mu, log_std = actor._mu_log_std(obs)
    dist = TransformedDistribution(Normal(mu, log_std.exp()), [TanhTransform(cache_size=1)])
    expected = dist.log_prob(action).sum(1, keepdim=True)
    assert torch.allclose(logp, expected, atol=1e-3)
    assert torch.allclose(actor(obs), torch.tanh(mu))


def test_sac_variant_trains_and_tunes_temperature():
    cfg = resolve_algo_config("a2pr_sac", "hopper-medium", {"batch_size": 32})
    assert cfg.policy_freq == 1 and cfg.w2 == 0.4  # the task preset applies
    alg = build_algorithm("a2pr_sac", cfg, 5, 2, 1.0, "cpu", 0)
    g = torch.Generator().manual_seed(0)
    from a2pr_core.data.dataset import Batch

    data = Batch(torch.randn(64, 5, generator=g), torch.rand(64, 2, generator=g) * 2 - 1, torch.randn(64, 1, generator=g),
                 torch.randn(64, 5, generator=g), torch.zeros(64, 1))
    t0 = float(alg.networks["temperature"].value().detach())
    for _ in range(20):
        m = alg.update(data)
    assert {"actor_loss", "temperature", "entropy", "vae_loss", "value_loss"} <= set(m)
    assert all(np.isfinite(float(v)) for v in m.values())
    assert float(alg.networks["temperature"].value().detach()) != t0
    with pytest.raises(ConfigError, match="init_temperature"):
        resolve_algo_config("a2pr_sac", None, {"init_temperature": 0})


def test_sac_checkpoint_roundtrip(tmp_path, hopper_hdf5, hopper_arrays):
    cfg = TrainConfig(algo="a2pr_sac", task="hopper-random", steps=20, eval_every=0, eval_episodes=0, mc_states=0,
                      checkpoint_every=20, log_every=10, overrides={"batch_size": 32})
    trainer = Trainer(cfg, load_dataset(str(hopper_hdf5)), tmp_path / "run")
    result = trainer.run()
    ckpt = load_checkpoint(result.checkpoint)
    obs = hopper_arrays["observations"][:16]
    assert np.array_equal(ckpt.policy.act(obs), trainer.policy().act(obs))
