"""A2PR: Adaptive Advantage-Guided Policy Regularization (Liu et al., ICML 2024).

The order of one step follows the authors' code (docs/algorithm.md section 2): critics, V, the
advantage-guided VAE (EPBL), and every ``policy_freq`` steps the actor (AAPC) and the targets.
The advantages of the VAE and actor steps use V(s) as it was *before* this step's V update, as
the official code does (its ``value`` tensor is computed before ``value_optimizer.step()``).

AAPC's constraint (the action the actor is pulled toward, and where) differs between the
variants; each variant is one rule below, and ``constraint_rule`` picks the config's once.
A rule returns a mask in units of ``w2``; the actor step multiplies by ``w2``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

import torch

from a2pr_core import losses
from a2pr_core.algos.base import Metrics
from a2pr_core.algos.td3 import TD3Family
from a2pr_core.config import A2PRConfig
from a2pr_core.data.dataset import Batch
from a2pr_core.nets import ARCHS, VAE, ValueNet
from a2pr_core.torchutil import optimizer_step, seeded_init


class _ActionVAE(Protocol):
    """What AAPC uses of a VAE: ``nets.VAE`` or its stacked form (``stacked.StackedVAE``)."""

    def __call__(self, obs: torch.Tensor, act: torch.Tensor, z: torch.Tensor) -> Any: ...

    def decode(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor: ...


class _Q1(Protocol):
    """What AAPC uses of the critic: ``nets.TwinQ`` or ``stacked.StackedTwinQ``."""

    def q1_value(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor: ...


class AAPCInputs(NamedTuple):
    """What a constraint rule may read (A2PR's and A2PR-SAC's actor steps fill it)."""

    s: torch.Tensor
    a: torch.Tensor  # the dataset's actions
    pi: torch.Tensor  # the actor's actions (A2PR-SAC: the sampled a_pi)
    v_old: torch.Tensor  # V(s) from before this step's V update
    adv_data: torch.Tensor  # Q1(s, a) - v_old
    critic: _Q1
    vae: _ActionVAE | None  # None without EPBL
    latent_noise: Callable[[], torch.Tensor]  # a draw of the VAE's N(0, 1) latent


class Constraint(NamedTuple):
    """A rule's answer: per sample, the action to pull ``pi`` toward and how hard."""

    target: torch.Tensor
    mask: torch.Tensor  # the constraint's weight in units of w2: 0 or 1
    chose_vae: torch.Tensor  # where the target is the VAE's action


ConstraintRule = Callable[[A2PRConfig, AAPCInputs], Constraint]


def official_rule(cfg: A2PRConfig, x: AAPCInputs) -> Constraint:
    """The authors' code: ``VAE(s, pi)``, not detached (their gradient reaches the actor through
    the VAE too), where its advantage is at least the data action's, else ``a``; the mask is
    ``1(A_vae >= eps_A) OR 1(A_data > eps_A)``, or 1 everywhere without AAPC."""
    assert x.vae is not None  # chosen only with EPBL
    a_vae, _, _ = x.vae(x.s, x.pi, x.latent_noise())
    with torch.no_grad():
        adv_vae = x.critic.q1_value(x.s, a_vae) - x.v_old
    return Constraint(
        *losses.official_constraint(a_vae, x.a, adv_vae, x.adv_data, 1.0, cfg.advantage_threshold, cfg.use_aapc)
    )


def paper_rule(cfg: A2PRConfig, x: AAPCInputs) -> Constraint:
    """The paper's equations: ``a_bar``, the higher-advantage of ``a`` and a VAE sample (its
    latent clipped to [-0.5, 0.5]), or ``pi`` itself where that advantage is below eps_A (no
    advantage test without AAPC); detached; the mask is 1 everywhere."""
    assert x.vae is not None  # chosen only with EPBL
    with torch.no_grad():
        a_hat = x.vae.decode(x.s, x.latent_noise().clamp(-0.5, 0.5))
        adv_hat = x.critic.q1_value(x.s, a_hat) - x.v_old
    a_bar, chose_vae = losses.paper_constraint(
        a_hat, x.a, adv_hat, x.adv_data, x.pi.detach(), cfg.advantage_threshold, cfg.use_aapc
    )
    return Constraint(a_bar, torch.ones_like(x.adv_data), chose_vae)


def official_rule_without_epbl(cfg: A2PRConfig, x: AAPCInputs) -> Constraint:
    """No VAE: the dataset action, masked to the samples whose advantage exceeds eps_A."""
    return Constraint(x.a, (x.adv_data > cfg.advantage_threshold).to(x.a.dtype), _no_vae(x))


def paper_rule_without_epbl(cfg: A2PRConfig, x: AAPCInputs) -> Constraint:
    """No VAE: the dataset action where its advantage is at least eps_A, else ``pi`` itself."""
    target = torch.where(x.adv_data >= cfg.advantage_threshold, x.a, x.pi.detach())
    return Constraint(target, torch.ones_like(x.adv_data), _no_vae(x))


def rule_without_epbl_or_aapc(cfg: A2PRConfig, x: AAPCInputs) -> Constraint:
    """No VAE and no advantage test (either variant): the dataset action on every sample."""
    return Constraint(x.a, torch.ones_like(x.adv_data), _no_vae(x))


def _no_vae(x: AAPCInputs) -> torch.Tensor:
    return torch.zeros_like(x.adv_data, dtype=torch.bool)


def constraint_rule(cfg: A2PRConfig) -> ConstraintRule:
    """The rule of ``cfg``'s variant (official or paper), with or without EPBL; the AAPC
    ablation is a switch of the two rules with a VAE."""
    if cfg.use_epbl:
        return official_rule if cfg.variant == "official" else paper_rule
    if not cfg.use_aapc:
        return rule_without_epbl_or_aapc
    return official_rule_without_epbl if cfg.variant == "official" else paper_rule_without_epbl


class A2PR(TD3Family):
    """A2PR on TD3; the objective and every switch are documented on ``A2PRConfig``."""

    name = "a2pr"
    config: A2PRConfig

    def __init__(
        self, config: A2PRConfig, obs_dim: int, act_dim: int, max_action: float, device: torch.device, seed: int
    ) -> None:
        super().__init__(config, obs_dim, act_dim, max_action, device, seed)
        arch = ARCHS[config.arch]

        def build() -> dict[str, torch.nn.Module]:
            nets = self._td3_networks(arch)
            nets["value"] = ValueNet(obs_dim, arch.value)
            if config.use_epbl:
                nets["vae"] = VAE(obs_dim, act_dim, arch.vae, max_action)
            return nets

        lrs = {"actor": config.actor_lr, "critic": config.critic_lr, "value": config.value_lr}
        if config.use_epbl:
            lrs["vae"] = config.vae_lr
        self._install(seeded_init(seed, build), lrs)

    # Cached rather than set in __init__: stacked seeds (a2pr_core.stacked) build an A2PR without
    # running __init__. The config is frozen, so the rule is chosen once either way.
    @functools.cached_property
    def constraint(self) -> ConstraintRule:
        return constraint_rule(self.config)

    def _latent_noise(self, batch_size: int) -> torch.Tensor:
        return self.randn((batch_size, 2 * self.act_dim))

    def update(self, batch: Batch) -> Metrics:
        cfg = self.config
        self.total_it += 1
        s, a = batch.observations, batch.actions

        # 1. Critics (TD3): y is the TD target, next_action the smoothed a'.
        y, next_action, metrics = self.critic_step(batch)

        # 2. V; the advantages below use V(s) from before this update.
        v = self.networks["value"](s)
        with torch.no_grad():
            if cfg.variant == "official":
                nq1, nq2 = self.critic(batch.next_observations, next_action)
                y_v = losses.a2pr_value_target(batch.rewards, batch.dones, cfg.gamma, torch.minimum(nq1, nq2), y)
            else:
                q1, q2 = self.critic(s, a)
                y_v = torch.minimum(q1, q2)
        value_loss = losses.mse(v, y_v)
        optimizer_step(self.optimizers["value"], self.params("value"), value_loss)
        v_old = v.detach()
        metrics["value_loss"] = value_loss.detach()
        with torch.no_grad():
            adv_data = self.critic.q1_value(s, a) - v_old
        metrics["positive_adv_frac"] = losses.batch_mean((adv_data > cfg.advantage_threshold).float())

        # 3. EPBL: the VAE, its reconstruction weighted toward the actions that beat V.
        if cfg.use_epbl:
            f = losses.vae_sample_weights(adv_data, cfg.w1, cfg.advantage_threshold, cfg.advantage_weighted_vae)
            recon, mean, std = self.vae(s, a, self._latent_noise(s.shape[-2]))
            vae_loss, recon_term, kl = losses.vae_loss(recon, a, mean, std, f)
            optimizer_step(self.optimizers["vae"], self.params("vae"), vae_loss)
            metrics.update(vae_loss=vae_loss.detach(), vae_recon_loss=recon_term.detach(), vae_kl=kl.detach())

        # 4. AAPC, every policy_freq steps: the actor, pulled toward the rule's action; the target nets.
        if self.total_it % cfg.policy_freq == 0:
            pi = self.actor(s)
            q_pi = self.critic.q1_value(s, pi)
            lmbda = losses.q_normalizer(cfg.alpha, q_pi)
            noise = functools.partial(self._latent_noise, s.shape[-2])
            inputs = AAPCInputs(s, a, pi, v_old, adv_data, self.critic, self.vae if cfg.use_epbl else None, noise)
            target, mask, chose_vae = self.constraint(cfg, inputs)
            weight = cfg.w2 * mask
            actor_loss, bc_loss = losses.regularized_actor_loss(lmbda, q_pi, pi, target, weight)
            optimizer_step(self.optimizers["actor"], self.params("actor"), actor_loss)
            metrics.update(
                actor_loss=actor_loss.detach(),
                bc_loss=bc_loss.detach(),
                lmbda=lmbda,
                q_pi_mean=losses.batch_mean(q_pi.detach()),
                vae_choice_frac=losses.batch_mean(chose_vae.float()),
                constraint_weight_mean=losses.batch_mean(weight.detach()),
            )
            self.soft_update_targets()
        return metrics
