"""IQL (Kostrikov et al., ICLR 2022) as its authors compute it for Gym-MuJoCo; see ``IQLConfig``.

The reference is ikostrikov/implicit_q_learning: ``learner.py`` (``_update_jit``: V, then the
actor with the new V and the target critics, then Q with the new V, then the target critics),
``critic.py``, ``actor.py``, ``policy.py``, ``common.py`` (orthogonal initialization),
``train_offline.py`` (the reward rescaling) and ``dataset_utils.py`` (actions clipped to
``1 - 1e-5``); ``tests/core/test_reference_iql.py`` checks every step against a transcription
of it. ``variant="deterministic"`` keeps a2pr's earlier IQL step for results made with it.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import torch

from a2pr_core import losses
from a2pr_core.algos.base import Algorithm, Metrics
from a2pr_core.config import IQLConfig
from a2pr_core.data.dataset import Batch, Dataset
from a2pr_core.nets import ARCHS, Actor, GaussianActor, TwinQ, ValueNet, orthogonal_init_
from a2pr_core.torchutil import optimizer_step, seeded_init, soft_update

# dataset_utils.D4RLDataset(clip_to_eps=True, eps=1e-5): the log-likelihood of an action on the
# boundary of the action box stays finite.
ACTION_CLIP_EPS = 1e-5
# train_offline.make_env_and_dataset: the environments whose rewards the authors rescale.
REWARD_SCALED_ENVS = ("halfcheetah", "walker2d", "hopper")


def authors_reward_scale(dataset: Dataset) -> float:
    """``1000 / (max - min)`` of the dataset's undiscounted episode returns, episodes cut where
    the authors' ``D4RLDataset`` cuts them: at a terminal, where the next row's observation is
    not this row's next observation (a reset, so a timeout too), and at the end."""
    obs, nxt = dataset.observations, dataset.next_observations
    cut = np.zeros(len(dataset), dtype=bool)
    cut[:-1] = (np.linalg.norm(obs[1:] - nxt[:-1], axis=1) > 1e-6) | (dataset.terminals[:-1] == 1)
    cut[-1] = True
    starts = np.concatenate([[0], np.flatnonzero(cut)[:-1] + 1])
    returns = np.add.reduceat(dataset.rewards.astype(np.float64).reshape(-1), starts)
    spread = float(returns.max() - returns.min())
    if not spread > 0:
        raise ValueError(
            f"iql: reward_scaling='authors' divides by the spread of the dataset's episode returns, and all "
            f"{len(returns)} episodes return {returns[0]:g}; use reward_scaling='none'"
        )
    return 1000.0 / spread


class IQL(Algorithm):
    name = "iql"
    config: IQLConfig
    schedule_steps = 0  # the actor's cosine spans this many updates: the run's steps (prepare); 0: none

    def __init__(
        self, config: IQLConfig, obs_dim: int, act_dim: int, max_action: float, device: torch.device, seed: int
    ) -> None:
        super().__init__(config, obs_dim, act_dim, max_action, device, seed)
        arch = ARCHS["baseline"]
        authors = config.variant == "authors"

        def build() -> dict[str, torch.nn.Module]:
            if authors:  # built, then initialized, in this order (the draws of every authors' cell)
                actor = GaussianActor(obs_dim, act_dim, arch.actor, max_action)
                critic = TwinQ(obs_dim, act_dim, arch.critic)
                value = ValueNet(obs_dim, arch.value)
                for module in (actor, critic, value):
                    orthogonal_init_(module)
                return {"actor": actor, "critic": critic, "critic_target": copy.deepcopy(critic), "value": value}
            # The earlier IQL's construction order (critic, actor, value): the same initial weights.
            twin = TwinQ(obs_dim, act_dim, arch.critic)
            return {
                "actor": Actor(obs_dim, act_dim, arch.actor, max_action),
                "critic": twin,
                "critic_target": copy.deepcopy(twin),
                "value": ValueNet(obs_dim, arch.value),
            }

        self._install(
            seeded_init(seed, build),
            {"actor": config.actor_lr, "critic": config.critic_lr, "value": config.value_lr},
        )

    def prepare(self, dataset: Dataset, env_id: str, steps: int) -> None:
        cfg = self.config
        self.schedule_steps = steps
        if cfg.reward_scaling == "authors" and any(e in env_id.lower() for e in REWARD_SCALED_ENVS):
            self.reward_scale = authors_reward_scale(dataset)

    def actor_lr(self, updates_done: int) -> float:
        """The actor's learning rate for its update after ``updates_done`` others: optax's
        ``cosine_decay_schedule(actor_lr, schedule_steps)``, constant when not scheduled."""
        cfg = self.config
        if cfg.actor_lr_schedule == "constant" or not self.schedule_steps:
            return cfg.actor_lr
        done = min(updates_done, self.schedule_steps)
        return cfg.actor_lr * 0.5 * (1.0 + math.cos(math.pi * done / self.schedule_steps))

    def update(self, batch: Batch) -> Metrics:
        if self.config.variant == "deterministic":
            return self._update_deterministic(batch)
        cfg = self.config
        self.total_it += 1
        s = batch.observations
        limit = (1.0 - ACTION_CLIP_EPS) * self.max_action
        a = batch.actions.clamp(-limit, limit)
        # V: expectile regression onto the target critics' min.
        with torch.no_grad():
            tq1, tq2 = self.networks["critic_target"](s, a)
            target_q = torch.minimum(tq1, tq2)
        value_loss = losses.expectile_loss(target_q - self.networks["value"](s), cfg.expectile)
        optimizer_step(self.optimizers["value"], self.params("value"), value_loss)
        # Actor: advantage-weighted log-likelihood, the advantage from the new V.
        with torch.no_grad():
            adv = target_q - self.networks["value"](s)
            weights = torch.exp(cfg.beta * adv).clamp(max=cfg.max_exp_adv)
        actor = self.networks["actor"]
        assert isinstance(actor, GaussianActor)
        actor_loss = -losses.batch_mean(weights * actor.log_prob(s, a))
        self.optimizers["actor"].param_groups[0]["lr"] = self.actor_lr(self.total_it - 1)
        optimizer_step(self.optimizers["actor"], self.params("actor"), actor_loss)
        # Q: one-step TD onto the new V(s').
        with torch.no_grad():
            next_v = self.networks["value"](batch.next_observations)
            y = losses.td_target(batch.rewards * self.reward_scale, batch.dones, cfg.gamma, next_v)
        q1, q2 = self.critic(s, a)
        critic_loss = losses.twin_critic_loss(q1, q2, y)
        optimizer_step(self.optimizers["critic"], self.params("critic"), critic_loss)
        soft_update(self.networks["critic_target"], self.critic, cfg.tau)
        return {
            "critic_loss": critic_loss.detach(),
            "value_loss": value_loss.detach(),
            "actor_loss": actor_loss.detach(),
            "q_data_mean": losses.batch_mean(q1.detach()),
            "positive_adv_frac": losses.batch_mean((adv > 0).float()),
            "awr_weight_mean": losses.batch_mean(weights),
            "actor_log_std_mean": actor.log_std.detach().clamp(actor.log_std_min, actor.log_std_max).mean(),
        }

    def _update_deterministic(self, batch: Batch) -> Metrics:
        """a2pr's earlier IQL step (``variant="deterministic"``), unchanged."""
        cfg = self.config
        self.total_it += 1
        s, a = batch.observations, batch.actions
        with torch.no_grad():
            tq1, tq2 = self.networks["critic_target"](s, a)
            target_q = torch.minimum(tq1, tq2)
            next_v = self.networks["value"](batch.next_observations)
        # V: expectile regression onto the target critics.
        v = self.networks["value"](s)
        adv = target_q - v
        value_loss = losses.expectile_loss(adv, cfg.expectile)
        optimizer_step(self.optimizers["value"], self.params("value"), value_loss)
        # Q: one-step TD onto V(s').
        y = losses.td_target(batch.rewards * self.reward_scale, batch.dones, cfg.gamma, next_v)
        q1, q2 = self.critic(s, a)
        critic_loss = (losses.mse(q1, y) + losses.mse(q2, y)) / 2
        optimizer_step(self.optimizers["critic"], self.params("critic"), critic_loss)
        soft_update(self.networks["critic_target"], self.critic, cfg.tau)
        # Actor: advantage-weighted regression.
        pi = self.actor(s)
        if cfg.actor_lr_schedule == "cosine":
            self.optimizers["actor"].param_groups[0]["lr"] = self.actor_lr(self.total_it - 1)
        actor_loss, weights = losses.awr_actor_loss(pi, a, adv, cfg.beta, cfg.max_exp_adv)
        optimizer_step(self.optimizers["actor"], self.params("actor"), actor_loss)
        return {
            "critic_loss": critic_loss.detach(),
            "value_loss": value_loss.detach(),
            "actor_loss": actor_loss.detach(),
            "q_data_mean": losses.batch_mean(q1.detach()),
            "positive_adv_frac": losses.batch_mean((adv.detach() > 0).float()),
            "awr_weight_mean": losses.batch_mean(weights),
        }
