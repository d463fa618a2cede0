"""TD3+BC against an independent reference of its authors' training step.

Written from sfujim/TD3_BC and nothing of the project's algorithm code:

- ``TD3_BC.py``: ``Actor`` l1-l2-l3 (256, 256, ``max_action * tanh``), ``Critic`` l1-l3 and
  l4-l6 (256, 256 each), torch's default initialization and Adam(lr 3e-4) for both;
  ``train()``: noise ``(randn_like(action) * policy_noise).clamp(-noise_clip, noise_clip)``,
  ``next_action = (actor_target(s') + noise).clamp(-max_action, max_action)``, ``target_Q = r +
  not_done * discount * min(Q'_1, Q'_2)``, ``mse(Q1, y) + mse(Q2, y)``; every ``policy_freq``
  steps ``lmbda = alpha / Q.abs().mean().detach()``, ``-lmbda * Q.mean() + mse(pi, a)`` and the
  soft updates of both targets (only on those steps);
- ``main.py``: discount 0.99, tau 0.005, policy_noise 0.2 and noise_clip 0.5 (both times
  max_action), policy_freq 2, alpha 2.5, ``normalize=True``;
- ``utils.py``: ``not_done = 1 - terminals``, ``normalize_states(eps=1e-3)``: ``(s - mean) /
  (std + eps)``, numpy's std (ddof 0) over the dataset's states, the same for next states.

Shared with the project: the initial weights (copied), the batches' rows and the Gaussian draws
(the reference draws from a generator seeded like the algorithm's). Float64, Hopper-v5
transitions, 20 steps (10 actor updates); every loss and every parameter compared.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from a2pr_core import losses as project_losses
from a2pr_core.algos import build_algorithm
from a2pr_core.config import resolve_algo_config
from a2pr_core.data.dataset import Batch, ObservationNormalizer, TransitionBuffer

OBS, ACT, MAX_ACTION = 11, 3, 1.0
STEPS, SEED, BATCH = 20, 4, 256
# main.py's defaults
DISCOUNT, TAU = 0.99, 0.005
POLICY_NOISE, NOISE_CLIP = 0.2 * MAX_ACTION, 0.5 * MAX_ACTION
POLICY_FREQ, ALPHA = 2, 2.5
LR = 3e-4
STATE_EPS = 1e-3


class RefActor(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(OBS, 256), nn.Linear(256, 256), nn.Linear(256, ACT)

    def forward(self, state):
        a = F.relu(self.l1(state))
        a = F.relu(self.l2(a))
        return MAX_ACTION * torch.tanh(self.l3(a))


class RefCritic(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(OBS + ACT, 256), nn.Linear(256, 256), nn.Linear(256, 1)
        self.l4, self.l5, self.l6 = nn.Linear(OBS + ACT, 256), nn.Linear(256, 256), nn.Linear(256, 1)

    def forward(self, state, action):
        sa = torch.cat([state, action], 1)
        q1 = self.l3(F.relu(self.l2(F.relu(self.l1(sa)))))
        q2 = self.l6(F.relu(self.l5(F.relu(self.l4(sa)))))
        return q1, q2

    def Q1(self, state, action):
        sa = torch.cat([state, action], 1)
        return self.l3(F.relu(self.l2(F.relu(self.l1(sa)))))


def _linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


class AuthorsTD3BC:
    def __init__(self, alg, seed: int) -> None:
        gen = torch.Generator().manual_seed(seed)
        self.randn_like = lambda t: torch.randn(t.shape, generator=gen, dtype=t.dtype)
        self.actor, self.critic = RefActor().double(), RefCritic().double()
        with torch.no_grad():
            for mine, ref in ((alg.networks["actor"], self.actor), (alg.networks["critic"], self.critic)):
                src, dst = _linears(mine), _linears(ref)
                assert [m.weight.shape for m in src] == [r.weight.shape for r in dst]
                for m, r in zip(src, dst):
                    r.weight.copy_(m.weight)
                    r.bias.copy_(m.bias)
        self.actor_target, self.critic_target = copy.deepcopy(self.actor), copy.deepcopy(self.critic)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=LR)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=LR)
        self.total_it = 0

    def nets(self) -> dict[str, nn.Module]:
        return {
            "actor": self.actor,
            "actor_target": self.actor_target,
            "critic": self.critic,
            "critic_target": self.critic_target,
        }

    def train(self, state, action, next_state, reward, not_done) -> dict[str, torch.Tensor]:
        self.total_it += 1
        out = {}
        with torch.no_grad():
            noise = (self.randn_like(action) * POLICY_NOISE).clamp(-NOISE_CLIP, NOISE_CLIP)
            next_action = (self.actor_target(next_state) + noise).clamp(-MAX_ACTION, MAX_ACTION)
            target_Q1, target_Q2 = self.critic_target(next_state, next_action)
            target_Q = reward + not_done * DISCOUNT * torch.min(target_Q1, target_Q2)
        current_Q1, current_Q2 = self.critic(state, action)
        critic_loss = F.mse_loss(current_Q1, target_Q) + F.mse_loss(current_Q2, target_Q)
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step()
        out["critic_loss"] = critic_loss.detach()
        if self.total_it % POLICY_FREQ == 0:
            pi = self.actor(state)
            Q = self.critic.Q1(state, pi)
            lmbda = ALPHA / Q.abs().mean().detach()
            actor_loss = -lmbda * Q.mean() + F.mse_loss(pi, action)
            self.actor_optimizer.zero_grad()
            actor_loss.backward()
            self.actor_optimizer.step()
            with torch.no_grad():
                for net, tgt in ((self.critic, self.critic_target), (self.actor, self.actor_target)):
                    for param, target_param in zip(net.parameters(), tgt.parameters()):
                        target_param.data.copy_(TAU * param.data + (1 - TAU) * target_param.data)
            out.update(actor_loss=actor_loss.detach(), lmbda=lmbda.detach())
        return out


@pytest.fixture(autouse=True)
def float64():
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def authors_buffer(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """ReplayBuffer.convert_D4RL then normalize_states(eps=1e-3), in float64."""
    state = arrays["observations"].astype(np.float64)
    next_state = arrays["next_observations"].astype(np.float64)
    mean = state.mean(0, keepdims=True)
    std = state.std(0, keepdims=True) + STATE_EPS
    return {
        "state": (state - mean) / std,
        "action": arrays["actions"].astype(np.float64),
        "next_state": (next_state - mean) / std,
        "reward": arrays["rewards"].astype(np.float64).reshape(-1, 1),
        "not_done": 1.0 - arrays["terminals"].astype(np.float64).reshape(-1, 1),
    }


def run_both(arrays: dict[str, np.ndarray], steps: int = STEPS) -> None:
    cfg = resolve_algo_config("td3bc", "hopper-medium-replay")
    alg = build_algorithm("td3bc", cfg, OBS, ACT, MAX_ACTION, "cpu", SEED)
    ref = AuthorsTD3BC(alg, SEED)
    buf = authors_buffer(arrays)
    rng = np.random.default_rng(9)
    actor_steps = 0
    for step in range(1, steps + 1):
        idx = rng.integers(0, len(buf["state"]), BATCH)
        s, a, s2, r, nd = (
            torch.from_numpy(buf[k][idx]) for k in ("state", "action", "next_state", "reward", "not_done")
        )
        got = alg.update(Batch(s, a, r, s2, 1.0 - nd))
        want = ref.train(s, a, s2, r, nd)
        actor_steps += "actor_loss" in want
        for key, value in want.items():
            assert key in got, f"step {step}: our update reports no {key}"
            assert float(got[key]) == pytest.approx(float(value), rel=1e-12, abs=1e-14), (
                f"step {step} {key}: ours {float(got[key])!r}, authors' {float(value)!r}"
            )
        for name, r_net in ref.nets().items():
            for i, (m, q) in enumerate(zip(_linears(alg.networks[name]), _linears(r_net))):
                for kind in ("weight", "bias"):
                    err = (getattr(m, kind) - getattr(q, kind)).abs().max().item()
                    assert err <= 1e-12 * max(getattr(q, kind).abs().max().item(), 1e-3), (
                        f"step {step}: {name} layer {i} {kind} off by {err}"
                    )
    assert actor_steps == steps // POLICY_FREQ


def test_td3bc_equals_the_authors_train_step_for_step(hopper_arrays):
    assert hopper_arrays["terminals"].any()
    run_both(hopper_arrays)


def test_state_normalization_is_the_authors(hopper_arrays):
    """The project's buffer holds the states ``utils.normalize_states`` makes (float32 rows)."""
    cfg = resolve_algo_config("td3bc", "hopper-medium-replay")
    assert cfg.normalize_states is True
    norm = ObservationNormalizer.from_observations(hopper_arrays["observations"])
    from a2pr_core.data.dataset import Dataset

    ds = Dataset(
        **{
            k: hopper_arrays[k]
            for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")
        }
    )
    buf = TransitionBuffer(ds, norm, torch.device("cpu"))
    ref = authors_buffer(hopper_arrays)
    assert np.allclose(buf.observations.numpy(), ref["state"], rtol=1e-5, atol=1e-5)
    assert np.allclose(buf.next_observations.numpy(), ref["next_state"], rtol=1e-5, atol=1e-5)
    assert np.array_equal(buf.dones.numpy(), 1.0 - ref["not_done"])


@pytest.mark.parametrize("perturbation", ["BC term summed over actions", "noise not clipped", "targets every step"])
def test_the_reference_catches_a_changed_formula(hopper_arrays, monkeypatch, perturbation):
    if perturbation == "BC term summed over actions":
        real = project_losses.regularized_actor_loss
        monkeypatch.setattr(
            project_losses, "regularized_actor_loss", lambda lmbda, q, pi, a, w: real(lmbda, q, pi, a, w * ACT)
        )
    elif perturbation == "noise not clipped":
        monkeypatch.setattr(project_losses, "smoothed_target_action", lambda t, n, c, m: (t + n).clamp(-m, m))
    else:
        from a2pr_core.algos.td3 import TD3BC

        real_update = TD3BC.update

        def update(self, batch):
            out = real_update(self, batch)
            if self.total_it % self.config.policy_freq:
                self.soft_update_targets()
            return out

        monkeypatch.setattr(TD3BC, "update", update)
    with pytest.raises(AssertionError):
        run_both(hopper_arrays, steps=6)
