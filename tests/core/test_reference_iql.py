"""IQL against an independent reference of its authors' Gym-MuJoCo training step.

Written from ikostrikov/implicit_q_learning and nothing of the project's algorithm code:

- ``learner.py`` ``_update_jit``: ``update_v`` on the target critic, then the actor
  (``actor.update``) with the *new* value and the target critic, then ``update_q`` with the new
  value, then ``target_update``; the actor's optimizer ``optax.chain(scale_by_adam(),
  scale_by_schedule(cosine_decay_schedule(-actor_lr, max_steps)))``, the others
  ``optax.adam(lr)``; both transcribed below as optax computes them (a count per update, bias
  correction, ``eps`` outside the square root);
- ``critic.py``: ``weight = where(diff > 0, expectile, 1 - expectile)``, ``mean(weight diff^2)``;
  ``target_q = r + discount * mask * V(s')``, ``mean((q1 - t)^2 + (q2 - t)^2)``;
- ``actor.py``: ``exp_a = min(exp((min(q1, q2) - v) * temperature), 100)``,
  ``-mean(exp_a * dist.log_prob(a))``;
- ``policy.py`` ``NormalTanhPolicy(state_dependent_std=False, tanh_squash_distribution=False,
  log_std_min=-5.0)``: ``MultivariateNormalDiag(tanh(means), exp(clip(log_stds, -5, 2)))``;
- ``configs/mujoco_config.py``: lr 3e-4 each, hidden (256, 256), discount 0.99, expectile 0.7,
  temperature 3.0, tau 0.005 (literal below);
- ``dataset_utils.py`` ``D4RLDataset``: actions clipped to ``1 - 1e-5``, ``masks = 1 -
  terminals``, episodes cut where ``|obs[i+1] - next_obs[i]| > 1e-6`` or at a terminal, no state
  normalization; ``train_offline.py`` ``normalize``: rewards ``/ (max - min episode return) *
  1000`` on hopper.

Shared with the project: the initial weights (copied), the batches' rows (the project gets the
raw rows, the reference the rows after the authors' dataset pipeline) and nothing else; float64,
Hopper-v5 transitions, 20 steps, every loss and every parameter compared.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from a2pr_core import losses as project_losses
from a2pr_core.algos import build_algorithm
from a2pr_core.config import resolve_algo_config
from a2pr_core.data.dataset import Batch, Dataset

OBS, ACT = 11, 3
STEPS, SEED, BATCH = 20, 5, 256
MAX_STEPS = 50  # the run's length, over which the actor's learning rate decays

# configs/mujoco_config.py
ACTOR_LR = VALUE_LR = CRITIC_LR = 3e-4
HIDDEN = (256, 256)
DISCOUNT = 0.99
EXPECTILE = 0.7
TEMPERATURE = 3.0
TAU = 0.005
# policy.py / learner.py
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
EXP_ADV_MAX = 100.0
# optax.scale_by_adam's defaults
B1, B2, EPS = 0.9, 0.999, 1e-8
# dataset_utils.D4RLDataset
CLIP_EPS = 1e-5


class RefPolicy(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.l1, self.l2 = nn.Linear(OBS, HIDDEN[0]), nn.Linear(HIDDEN[0], HIDDEN[1])
        self.means = nn.Linear(HIDDEN[1], ACT)
        self.log_stds = nn.Parameter(torch.zeros(ACT))

    def dist(self, s):
        means = torch.tanh(self.means(F.relu(self.l2(F.relu(self.l1(s))))))
        scale = torch.exp(self.log_stds.clamp(LOG_STD_MIN, LOG_STD_MAX))
        return torch.distributions.Independent(torch.distributions.Normal(means, scale), 1)


class RefCritic(nn.Module):
    def __init__(self, n_in: int) -> None:
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(n_in, HIDDEN[0]), nn.Linear(HIDDEN[0], HIDDEN[1]), nn.Linear(HIDDEN[1], 1)

    def forward(self, x):
        return self.l3(F.relu(self.l2(F.relu(self.l1(x))))).squeeze(-1)


class RefDoubleCritic(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.c1, self.c2 = RefCritic(OBS + ACT), RefCritic(OBS + ACT)

    def forward(self, s, a):
        sa = torch.cat([s, a], -1)
        return self.c1(sa), self.c2(sa)


class OptaxAdam:
    """``optax.chain(scale_by_adam(), scale_by_schedule(schedule))`` with ``schedule(count)`` the
    (negative) step size of update ``count`` (0 first), applied as ``params + updates``."""

    def __init__(self, params, schedule) -> None:
        self.params = list(params)
        self.mu = [torch.zeros_like(p) for p in self.params]
        self.nu = [torch.zeros_like(p) for p in self.params]
        self.count = 0
        self.schedule = schedule

    @torch.no_grad()
    def apply(self, loss) -> None:
        grads = torch.autograd.grad(loss, self.params)
        step = self.schedule(self.count)
        self.count += 1
        for p, g, mu, nu in zip(self.params, grads, self.mu, self.nu):
            mu.mul_(B1).add_((1 - B1) * g)
            nu.mul_(B2).add_((1 - B2) * g * g)
            mu_hat = mu / (1 - B1**self.count)
            nu_hat = nu / (1 - B2**self.count)
            p.add_(step * mu_hat / (torch.sqrt(nu_hat) + EPS))


def cosine_decay_schedule(init_value: float, decay_steps: int):
    """optax.cosine_decay_schedule(init_value, decay_steps) with alpha 0."""
    return lambda count: init_value * 0.5 * (1 + math.cos(math.pi * min(count, decay_steps) / decay_steps))


def _linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


class AuthorsIQL:
    """The authors' ``Learner``: models, optimizers, ``_update_jit`` on a given batch."""

    def __init__(self, alg) -> None:
        self.actor, self.critic, self.value = RefPolicy().double(), RefDoubleCritic().double(), RefCritic(OBS).double()
        self.target_critic = RefDoubleCritic().double()
        nets = alg.networks
        with torch.no_grad():
            pairs = [
                (_linears(nets["actor"]), _linears(self.actor)),
                (_linears(nets["critic"]), _linears(self.critic)),
                (_linears(nets["critic_target"]), _linears(self.target_critic)),
                (_linears(nets["value"]), _linears(self.value)),
            ]
            for mine, ref in pairs:
                assert [m.weight.shape for m in mine] == [r.weight.shape for r in ref]
                for m, r in zip(mine, ref):
                    r.weight.copy_(m.weight)
                    r.bias.copy_(m.bias)
            assert nets["actor"].log_std.shape == self.actor.log_stds.shape
            self.actor.log_stds.copy_(nets["actor"].log_std)
        self.actor_opt = OptaxAdam(self.actor.parameters(), cosine_decay_schedule(-ACTOR_LR, MAX_STEPS))
        self.critic_opt = OptaxAdam(self.critic.parameters(), lambda _: -CRITIC_LR)
        self.value_opt = OptaxAdam(self.value.parameters(), lambda _: -VALUE_LR)

    def nets(self) -> dict[str, nn.Module]:
        return {"actor": self.actor, "critic": self.critic, "critic_target": self.target_critic, "value": self.value}

    def update(self, s, a, r, mask, s2) -> dict[str, torch.Tensor]:
        # update_v(target_critic, value, batch, expectile)
        with torch.no_grad():
            q1, q2 = self.target_critic(s, a)
            q = torch.minimum(q1, q2)
        diff = q - self.value(s)
        value_loss = (torch.where(diff > 0, EXPECTILE, 1 - EXPECTILE) * diff**2).mean()
        self.value_opt.apply(value_loss)
        # awr_update_actor(key, actor, target_critic, new_value, batch, temperature)
        with torch.no_grad():
            v = self.value(s)
            q1, q2 = self.target_critic(s, a)
            exp_a = torch.minimum(torch.exp((torch.minimum(q1, q2) - v) * TEMPERATURE), torch.tensor(EXP_ADV_MAX))
        actor_loss = -(exp_a * self.actor.dist(s).log_prob(a)).mean()
        self.actor_opt.apply(actor_loss)
        # update_q(critic, new_value, batch, discount)
        with torch.no_grad():
            target_q = r + DISCOUNT * mask * self.value(s2)
        c1, c2 = self.critic(s, a)
        critic_loss = ((c1 - target_q) ** 2 + (c2 - target_q) ** 2).mean()
        self.critic_opt.apply(critic_loss)
        # target_update(new_critic, target_critic, tau)
        with torch.no_grad():
            for p, tp in zip(self.critic.parameters(), self.target_critic.parameters()):
                tp.copy_(p * TAU + tp * (1 - TAU))
        return {
            "value_loss": value_loss.detach(),
            "actor_loss": actor_loss.detach(),
            "critic_loss": critic_loss.detach(),
        }


def authors_dataset(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """D4RLDataset and train_offline.normalize on the arrays, in float64."""
    obs, nxt = arrays["observations"].astype(np.float64), arrays["next_observations"].astype(np.float64)
    terminals = arrays["terminals"].astype(np.float64)
    dones_float = np.zeros(len(obs))
    for i in range(len(obs) - 1):
        if np.linalg.norm(obs[i + 1] - nxt[i]) > 1e-6 or terminals[i] == 1.0:
            dones_float[i] = 1
    dones_float[-1] = 1
    trajs: list[list[float]] = [[]]
    for i, rew in enumerate(arrays["rewards"].astype(np.float64)):
        trajs[-1].append(rew)
        if dones_float[i] == 1.0 and i + 1 < len(obs):
            trajs.append([])
    returns = sorted(sum(t) for t in trajs)
    rewards = arrays["rewards"].astype(np.float64) / (returns[-1] - returns[0]) * 1000.0
    lim = 1 - CLIP_EPS
    return {
        "s": obs,
        "a": np.clip(arrays["actions"].astype(np.float64), -lim, lim),
        "r": rewards,
        "mask": 1.0 - terminals,
        "s2": nxt,
        "scale": np.array(1000.0 / (returns[-1] - returns[0])),
    }


@pytest.fixture(autouse=True)
def float64():
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


@pytest.fixture
def arrays(hopper_arrays):
    """The fixture's Hopper-v5 transitions with some actions on the box's edge, as D4RL's have."""
    out = dict(hopper_arrays)
    acts = out["actions"].copy()
    acts[::40, 0], acts[::55, 2] = 1.0, -1.0
    out["actions"] = acts
    assert out["terminals"].any() and out["timeouts"].any()
    return out


def dataset_of(arrays: dict[str, np.ndarray]) -> Dataset:
    return Dataset(
        **{k: arrays[k] for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")}
    )


def ours(arrays: dict[str, np.ndarray], overrides: dict | None = None):
    cfg = resolve_algo_config("iql", "hopper-medium-replay", overrides)
    alg = build_algorithm("iql", cfg, OBS, ACT, 1.0, "cpu", SEED)
    alg.prepare(dataset_of(arrays), "Hopper-v5", MAX_STEPS)
    assert all(p.dtype == torch.float64 for m in alg.networks.values() for p in m.parameters())
    return alg


def run_both(arrays: dict[str, np.ndarray], overrides: dict | None = None, steps: int = STEPS) -> None:
    """Step ours and the authors' on the same rows; assert every loss and parameter equal."""
    alg = ours(arrays, overrides)
    ref = AuthorsIQL(alg)
    auth = authors_dataset(arrays)
    assert alg.reward_scale == pytest.approx(float(auth["scale"]), rel=1e-12)
    raw = {
        "s": arrays["observations"].astype(np.float64),
        "a": arrays["actions"].astype(np.float64),
        "r": arrays["rewards"].astype(np.float64)[:, None],
        "s2": arrays["next_observations"].astype(np.float64),
        "d": arrays["terminals"].astype(np.float64)[:, None],
    }
    rng = np.random.default_rng(7)
    clipped = 0
    for step in range(1, steps + 1):
        idx = rng.integers(0, len(raw["s"]), BATCH)
        clipped += int((np.abs(raw["a"][idx]) > 1 - CLIP_EPS).sum())
        got = alg.update(Batch(*(torch.from_numpy(raw[k][idx]) for k in ("s", "a", "r", "s2", "d"))))
        want = ref.update(*(torch.from_numpy(auth[k][idx]) for k in ("s", "a", "r", "mask", "s2")))
        for key, value in want.items():
            assert float(got[key]) == pytest.approx(float(value), rel=1e-11, abs=1e-13), (
                f"step {step} {key}: ours {float(got[key])!r}, authors' {float(value)!r}"
            )
        for name, r_net in ref.nets().items():
            for i, (m, r) in enumerate(zip(_linears(alg.networks[name]), _linears(r_net))):
                for kind in ("weight", "bias"):
                    p, q = getattr(m, kind), getattr(r, kind)
                    err = (p - q).abs().max().item()
                    assert err <= 1e-11 * max(q.abs().max().item(), 1e-3), (
                        f"step {step}: {name} layer {i} {kind} off by {err}"
                    )
        err = (alg.networks["actor"].log_std - ref.actor.log_stds).abs().max().item()
        assert err <= 1e-12, f"step {step}: actor log_std off by {err}"
    assert clipped > 0, "the batches should hold actions on the box's edge"
    # The actor's step size decays as optax's cosine over the run's MAX_STEPS.
    assert alg.optimizers["actor"].param_groups[0]["lr"] == pytest.approx(-ref.actor_opt.schedule(steps - 1))


def test_iql_equals_the_authors_update_step_for_step(arrays):
    assert resolve_algo_config("iql", "hopper-medium-replay").normalize_states is False, (
        "the authors' IQL does not normalize states"
    )
    run_both(arrays)


@pytest.mark.parametrize(
    "perturbation",
    [
        "expectile weight flipped",
        "critic loss halved (a2pr's earlier IQL)",
        "constant actor learning rate (a2pr's earlier IQL)",
        "rewards not rescaled (a2pr's earlier IQL)",
    ],
)
def test_the_reference_catches_a_changed_formula(arrays, monkeypatch, perturbation):
    """The comparison is sharp enough to see each of these changes."""
    overrides: dict = {}
    if perturbation.startswith("expectile"):
        real = project_losses.expectile_loss
        monkeypatch.setattr(project_losses, "expectile_loss", lambda diff, e: real(diff, 1.0 - e))
    elif perturbation.startswith("critic"):
        real_twin = project_losses.twin_critic_loss
        monkeypatch.setattr(project_losses, "twin_critic_loss", lambda q1, q2, y: real_twin(q1, q2, y) / 2)
    elif perturbation.startswith("constant"):
        overrides = {"actor_lr_schedule": "constant"}
    else:
        overrides = {"reward_scaling": "none"}
    with pytest.raises(AssertionError):
        run_both(arrays, overrides, steps=4)


def test_initialization_and_evaluation_are_the_authors(arrays):
    """Orthogonal(sqrt 2) weights and zero biases on every layer (common.default_init), log-std
    0; evaluation acts with the mean ``tanh(means)`` (temperature 0); value estimates come back in
    the dataset's reward units."""
    from a2pr_core.data.dataset import ObservationNormalizer
    from a2pr_core.policy import Policy

    alg = ours(arrays)
    for name in ("actor", "critic", "value"):
        for lin in _linears(alg.networks[name]):
            w = lin.weight
            gram = w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w
            assert torch.allclose(gram, 2.0 * torch.eye(gram.shape[0]), atol=1e-10), f"{name}: not orthogonal(sqrt 2)"
            assert torch.count_nonzero(lin.bias) == 0
    assert torch.count_nonzero(alg.networks["actor"].log_std) == 0
    ref = AuthorsIQL(alg)
    s = torch.from_numpy(arrays["observations"][:32].astype(np.float64))
    f32 = {k: copy.deepcopy(alg.networks[k]).float() for k in ("actor", "critic")}  # Policy acts in float32
    pol = Policy(f32["actor"], f32["critic"], ObservationNormalizer.identity(OBS), "cpu", alg.reward_scale)
    assert np.allclose(pol.act(s.numpy()), ref.actor.dist(s).mean.detach().numpy(), rtol=0, atol=1e-6)
    a = torch.from_numpy(arrays["actions"][:32].astype(np.float64))
    q_scaled = ref.critic.c1(torch.cat([s, a], -1)).detach().numpy()
    assert np.allclose(pol.q_value(s.numpy(), a.numpy()) * alg.reward_scale, q_scaled, rtol=1e-5, atol=1e-5)


def test_rewards_are_rescaled_on_locomotion_only(arrays):
    alg = build_algorithm("iql", resolve_algo_config("iql", "maze"), OBS, ACT, 1.0, "cpu", 0)
    alg.prepare(dataset_of(arrays), "a2pr/MultiTargetMaze-v0", MAX_STEPS)
    assert alg.reward_scale == 1.0
    legacy = resolve_algo_config("iql", "hopper-medium", {"reward_scaling": "none"})
    alg = build_algorithm("iql", legacy, OBS, ACT, 1.0, "cpu", 0)
    alg.prepare(dataset_of(arrays), "Hopper-v5", MAX_STEPS)
    assert alg.reward_scale == 1.0
    same = dict(arrays, rewards=np.ones_like(arrays["rewards"]), terminals=np.zeros_like(arrays["terminals"]))
    same["observations"] = arrays["next_observations"].copy()
    same["observations"][1:] = same["next_observations"][:-1]  # one long episode
    alg = build_algorithm("iql", resolve_algo_config("iql", "hopper-medium"), OBS, ACT, 1.0, "cpu", 0)
    with pytest.raises(ValueError, match="reward_scaling='none'"):
        alg.prepare(dataset_of(same), "Hopper-v5", MAX_STEPS)
