"""The TD3 machinery A2PR and TD3+BC share (Fujimoto et al., 2018): twin critics with clipped
double-Q, target policy smoothing, delayed actor and target updates."""

from __future__ import annotations

import copy
from typing import Any

import torch

from a2pr_core import losses
from a2pr_core.algos.base import Algorithm, Metrics
from a2pr_core.data.dataset import Batch
from a2pr_core.nets import Actor, ArchSpec, TwinQ
from a2pr_core.torchutil import optimizer_step, seeded_init, soft_update


class TD3Family(Algorithm):
    """Actor, twin critics and their targets; ``critic_step`` and ``soft_update_targets``."""

    def _td3_networks(self, arch: ArchSpec) -> dict[str, torch.nn.Module]:
        actor = Actor(self.obs_dim, self.act_dim, arch.actor, self.max_action)
        critic = TwinQ(self.obs_dim, self.act_dim, arch.critic)
        return {
            "actor": actor,
            "actor_target": copy.deepcopy(actor),
            "critic": critic,
            "critic_target": copy.deepcopy(critic),
        }

    def critic_step(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, Metrics]:
        """TD3 critic update. Returns (TD target y, the smoothed next action a', metrics)."""
        cfg = self.config
        with torch.no_grad():
            noise = self.randn(batch.actions.shape[-2:]) * (cfg.policy_noise * self.max_action)
            next_action = losses.smoothed_target_action(
                self.networks["actor_target"](batch.next_observations),
                noise,
                cfg.noise_clip * self.max_action,
                self.max_action,
            )
            tq1, tq2 = self.networks["critic_target"](batch.next_observations, next_action)
            y = losses.td_target(batch.rewards, batch.dones, cfg.gamma, torch.minimum(tq1, tq2))
        q1, q2 = self.critic(batch.observations, batch.actions)
        critic_loss = losses.twin_critic_loss(q1, q2, y)
        optimizer_step(self.optimizers["critic"], self.params("critic"), critic_loss)
        return y, next_action, {"critic_loss": critic_loss.detach(), "q_data_mean": losses.batch_mean(q1.detach())}

    def soft_update_targets(self) -> None:
        soft_update(self.networks["critic_target"], self.critic, self.config.tau)
        soft_update(self.networks["actor_target"], self.actor, self.config.tau)


class TD3BC(TD3Family):
    """TD3+BC; see ``TD3BCConfig`` for the objective."""

    name = "td3bc"

    def __init__(
        self, config: Any, obs_dim: int, act_dim: int, max_action: float, device: torch.device, seed: int
    ) -> None:
        super().__init__(config, obs_dim, act_dim, max_action, device, seed)
        from a2pr_core.nets import ARCHS

        nets = seeded_init(seed, lambda: self._td3_networks(ARCHS["baseline"]))
        self._install(nets, {"actor": config.actor_lr, "critic": config.critic_lr})

    def update(self, batch: Batch) -> Metrics:
        self.total_it += 1
        _, _, metrics = self.critic_step(batch)
        if self.total_it % self.config.policy_freq == 0:
            pi = self.actor(batch.observations)
            q_pi = self.critic.q1_value(batch.observations, pi)
            lmbda = losses.q_normalizer(self.config.alpha, q_pi)
            actor_loss, bc = losses.regularized_actor_loss(lmbda, q_pi, pi, batch.actions, 1.0)
            optimizer_step(self.optimizers["actor"], self.params("actor"), actor_loss)
            self.soft_update_targets()
            metrics.update(
                actor_loss=actor_loss.detach(),
                bc_loss=bc.detach(),
                lmbda=lmbda,
                q_pi_mean=losses.batch_mean(q_pi.detach()),
            )
        return metrics
