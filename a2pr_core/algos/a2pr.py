"""A2PR: Adaptive Advantage-Guided Policy Regularization (Liu et al., ICML 2024).

The order of one step follows the authors' code (docs/algorithm.md section 2): critics, V, the
advantage-guided VAE (EPBL), and every ``policy_freq`` steps the actor (AAPC) and the targets.
The advantages of the VAE and actor steps use V(s) as it was *before* this step's V update, as
the official code does (its ``value`` tensor is computed before ``value_optimizer.step()``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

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

    def _latent_noise(self, batch_size: int) -> torch.Tensor:
        return self.randn((batch_size, 2 * self.act_dim))

    def update(self, batch: Batch) -> Metrics:
        cfg = self.config
        self.total_it += 1
        s, a = batch.observations, batch.actions
        y, next_action, metrics = self.critic_step(batch)

        # 2. Value.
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

        # 3. EPBL: the advantage-weighted VAE.
        if cfg.use_epbl:
            vae = self.vae
            f = losses.vae_sample_weights(adv_data, cfg.w1, cfg.advantage_threshold, cfg.advantage_weighted_vae)
            recon, mean, std = vae(s, a, self._latent_noise(s.shape[-2]))
            vae_loss, recon_term, kl = losses.vae_loss(recon, a, mean, std, f)
            optimizer_step(self.optimizers["vae"], self.params("vae"), vae_loss)
            metrics.update(vae_loss=vae_loss.detach(), vae_recon_loss=recon_term.detach(), vae_kl=kl.detach())

        # 4. AAPC: the actor, every policy_freq steps.
        if self.total_it % cfg.policy_freq == 0:
            metrics.update(self._actor_step(s, a, v_old, adv_data))
            self.soft_update_targets()
        return metrics

    def _actor_step(self, s: torch.Tensor, a: torch.Tensor, v_old: torch.Tensor, adv_data: torch.Tensor) -> Metrics:
        cfg = self.config
        pi = self.actor(s)
        q_pi = self.critic.q1_value(s, pi)
        lmbda = losses.q_normalizer(cfg.alpha, q_pi)
        target, weight, chose_vae = aapc_target(
            cfg,
            self.vae if "vae" in self.networks else None,
            self.critic,
            s,
            a,
            pi,
            v_old,
            adv_data,
            lambda: self._latent_noise(s.shape[-2]),
        )
        actor_loss, constraint = losses.regularized_actor_loss(lmbda, q_pi, pi, target, weight)
        optimizer_step(self.optimizers["actor"], self.params("actor"), actor_loss)
        return {
            "actor_loss": actor_loss.detach(),
            "bc_loss": constraint.detach(),
            "lmbda": lmbda,
            "q_pi_mean": losses.batch_mean(q_pi.detach()),
            "vae_choice_frac": losses.batch_mean(chose_vae.float()),
            "constraint_weight_mean": losses.batch_mean(weight.detach()),
        }


def aapc_target(
    cfg: A2PRConfig,
    vae: _ActionVAE | None,
    critic: _Q1,
    s: torch.Tensor,
    a: torch.Tensor,
    pi: torch.Tensor,
    v_old: torch.Tensor,
    adv_data: torch.Tensor,
    latent_noise: Callable[[], torch.Tensor],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """AAPC's constraint target and per-sample weight for the actor's action ``pi`` (A2PR's and
    A2PR-SAC's, docs/algorithm.md section 2). ``vae`` is a ``VAE`` (or its stacked form) or None
    without EPBL, ``critic`` a ``TwinQ`` (or stacked). Returns (target, weight, chose_vae).

    - official: target ``VAE(s, pi)`` (not detached) where its advantage is at least the data
      action's, else ``a``; weight ``w2 * (1(A_vae >= eps_A) OR 1(A_data > eps_A))``.
    - paper: target ``a_bar`` (the higher-advantage of ``a`` and a VAE sample, or ``pi`` itself
      where that advantage is below eps_A), detached; weight ``w2``.
    - without EPBL (no ``vae``): the dataset action is the only candidate.
    - without AAPC: no advantage test, weight ``w2`` on every sample.
    ``latent_noise()`` draws the VAE's N(0, 1) latent (once, and only where a VAE is used).
    """
    if vae is None:
        chose_vae = torch.zeros_like(adv_data, dtype=torch.bool)
        if not cfg.use_aapc:
            return a, torch.full_like(adv_data, cfg.w2), chose_vae
        if cfg.variant == "official":
            return a, cfg.w2 * (adv_data > cfg.advantage_threshold).to(a.dtype), chose_vae
        target = torch.where(adv_data >= cfg.advantage_threshold, a, pi.detach())
        return target, torch.full_like(adv_data, cfg.w2), chose_vae
    if cfg.variant == "official":
        # The policy's action through encoder and decoder, not detached (official code).
        a_vae, _, _ = vae(s, pi, latent_noise())
        with torch.no_grad():
            adv_vae = critic.q1_value(s, a_vae) - v_old
        return losses.official_constraint(a_vae, a, adv_vae, adv_data, cfg.w2, cfg.advantage_threshold, cfg.use_aapc)
    with torch.no_grad():
        a_hat = vae.decode(s, latent_noise().clamp(-0.5, 0.5))
        adv_hat = critic.q1_value(s, a_hat) - v_old
    target, chose_vae = losses.paper_constraint(
        a_hat, a, adv_hat, adv_data, pi.detach(), cfg.advantage_threshold, cfg.use_aapc
    )
    return target, torch.full_like(adv_data, cfg.w2), chose_vae
