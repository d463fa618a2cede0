"""A2PR on SAC (the paper's TD3-vs-SAC comparison); the objective is on ``A2PRSACConfig``.

The value network, the advantage-guided VAE (EPBL) and the advantage-adaptive constraint (AAPC)
are A2PR's; the actor is a tanh-Gaussian with an auto-tuned entropy temperature, the critics
back up the soft value. The step order follows the official A2PR code: critics, V, VAE, actor,
targets; advantages use V(s) from before this step's V update. ``variant`` applies to every step
as in A2PR: the V target (official: ``min(r + gamma (1-d) soft backup of the updated critics, y)``,
paper: ``min_i Q_i(s, a)``) and the actor's constraint (``a2pr.constraint_rule``'s rule on the
sampled action ``a_pi``: official ``VAE(s, a_pi)`` with the 0-or-w2 weight, paper ``a_bar`` with
``w2``).
"""

from __future__ import annotations

import copy
import functools
import math
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from a2pr_core import losses
from a2pr_core.algos.a2pr import AAPCInputs, constraint_rule
from a2pr_core.algos.base import Algorithm, Metrics
from a2pr_core.config import A2PRSACConfig
from a2pr_core.data.dataset import Batch
from a2pr_core.nets import ARCHS, VAE, TwinQ, ValueNet, mlp
from a2pr_core.torchutil import optimizer_step, seeded_init, soft_update

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class GaussianActor(nn.Module):
    """tanh-squashed Gaussian policy. ``forward`` is the deterministic mean action (what
    evaluation uses), ``sample`` a reparameterized action with its log-probability."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], max_action: float) -> None:
        super().__init__()
        self.net = mlp(obs_dim, hidden, 2 * act_dim)
        self.max_action = float(max_action)
        self.act_dim = act_dim

    def _mu_log_std(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_std = self.net(obs).chunk(2, dim=1)
        return mu, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.max_action * torch.tanh(self._mu_log_std(obs)[0])

    def sample(self, obs: torch.Tensor, eps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_std = self._mu_log_std(obs)
        std = log_std.exp()
        u = mu + std * eps
        log_prob = (-0.5 * eps.square() - log_std - 0.5 * math.log(2 * math.pi)).sum(1, keepdim=True)
        # tanh change of variables, in the numerically stable form
        log_prob = log_prob - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(1, keepdim=True)
        return self.max_action * torch.tanh(u), log_prob


class A2PRSAC(Algorithm):
    name = "a2pr_sac"
    config: A2PRSACConfig

    def __init__(
        self, config: A2PRSACConfig, obs_dim: int, act_dim: int, max_action: float, device: torch.device, seed: int
    ) -> None:
        super().__init__(config, obs_dim, act_dim, max_action, device, seed)
        arch = ARCHS[config.arch]

        def build() -> dict[str, nn.Module]:
            critic = TwinQ(obs_dim, act_dim, arch.critic)
            nets: dict[str, nn.Module] = {
                "actor": GaussianActor(obs_dim, act_dim, arch.actor, max_action),
                "critic": critic,
                "critic_target": copy.deepcopy(critic),
                "value": ValueNet(obs_dim, arch.value),
                "temperature": _LogTemperature(config.init_temperature),
            }
            if config.use_epbl:
                nets["vae"] = VAE(obs_dim, act_dim, arch.vae, max_action)
            return nets

        lrs = {
            "actor": config.actor_lr,
            "critic": config.critic_lr,
            "value": config.value_lr,
            "temperature": config.temperature_lr,
        }
        if config.use_epbl:
            lrs["vae"] = config.vae_lr
        self._install(seeded_init(seed, build), lrs)
        self.target_entropy = config.target_entropy or -float(act_dim)
        self.constraint = constraint_rule(config)

    @property
    def actor(self) -> GaussianActor:
        return cast(GaussianActor, self.networks["actor"])

    @property
    def temperature(self) -> _LogTemperature:
        return cast(_LogTemperature, self.networks["temperature"])

    def update(self, batch: Batch) -> Metrics:
        cfg = self.config
        self.total_it += 1
        s, a = batch.observations, batch.actions
        temp = self.temperature.value().detach()
        with torch.no_grad():
            next_action, next_logp = self.actor.sample(batch.next_observations, self.randn(a.shape))
            tq1, tq2 = self.networks["critic_target"](batch.next_observations, next_action)
            y = losses.td_target(batch.rewards, batch.dones, cfg.gamma, torch.minimum(tq1, tq2) - temp * next_logp)
        q1, q2 = self.critic(s, a)
        critic_loss = losses.twin_critic_loss(q1, q2, y)
        optimizer_step(self.optimizers["critic"], self.params("critic"), critic_loss)
        metrics: Metrics = {"critic_loss": critic_loss.detach(), "q_data_mean": q1.detach().mean()}

        v = self.networks["value"](s)
        with torch.no_grad():
            if cfg.variant == "official":
                nq1, nq2 = self.critic(batch.next_observations, next_action)
                backup = torch.minimum(nq1, nq2) - temp * next_logp
                y_v = torch.minimum(losses.td_target(batch.rewards, batch.dones, cfg.gamma, backup), y)
            else:
                y_v = torch.minimum(*self.critic(s, a))
        value_loss = F.mse_loss(v, y_v)
        optimizer_step(self.optimizers["value"], self.params("value"), value_loss)
        v_old = v.detach()
        with torch.no_grad():
            adv_data = self.critic.q1_value(s, a) - v_old
        metrics.update(
            value_loss=value_loss.detach(), positive_adv_frac=(adv_data > cfg.advantage_threshold).float().mean()
        )

        if cfg.use_epbl:
            f = losses.vae_sample_weights(adv_data, cfg.w1, cfg.advantage_threshold, cfg.advantage_weighted_vae)
            recon, mean, std = self.vae(s, a, self.randn((len(s), 2 * self.act_dim)))
            vae_loss, _, _ = losses.vae_loss(recon, a, mean, std, f)
            optimizer_step(self.optimizers["vae"], self.params("vae"), vae_loss)
            metrics["vae_loss"] = vae_loss.detach()

        if self.total_it % cfg.policy_freq == 0:
            a_pi, logp = self.actor.sample(s, self.randn(a.shape))
            q_pi = self.critic.q1_value(s, a_pi)
            lmbda = losses.q_normalizer(cfg.alpha, q_pi)
            noise = functools.partial(self.randn, (len(s), 2 * self.act_dim))
            inputs = AAPCInputs(s, a, a_pi, v_old, adv_data, self.critic, self.vae if cfg.use_epbl else None, noise)
            target, mask, chose = self.constraint(cfg, inputs)
            reg_loss, constraint = losses.regularized_actor_loss(lmbda, q_pi, a_pi, target, cfg.w2 * mask)
            actor_loss = reg_loss + temp * logp.mean()
            optimizer_step(self.optimizers["actor"], self.params("actor"), actor_loss)
            log_temp = self.temperature.log_value
            temp_loss = -(log_temp * (logp.detach() + self.target_entropy)).mean()
            optimizer_step(self.optimizers["temperature"], [log_temp], temp_loss)
            metrics.update(
                actor_loss=actor_loss.detach(),
                bc_loss=constraint.detach(),
                lmbda=lmbda,
                q_pi_mean=q_pi.detach().mean(),
                vae_choice_frac=chose.float().mean(),
                temperature=temp,
                entropy=-logp.detach().mean(),
            )
        soft_update(self.networks["critic_target"], self.critic, cfg.tau)
        return metrics


class _LogTemperature(nn.Module):
    """The entropy temperature as a learnable log-value (a module, so it checkpoints like the rest)."""

    def __init__(self, init: float) -> None:
        super().__init__()
        self.log_value = nn.Parameter(torch.tensor(math.log(init)))

    def value(self) -> torch.Tensor:
        return self.log_value.exp()
