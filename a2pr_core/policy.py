"""The evaluable policy: actor and critic behind the training observation normalizer.

The learner's inline evaluation and the Ray evaluators both act through this one class, so
they agree bit for bit on what an observation maps to.
"""

from __future__ import annotations

from typing import cast

import numpy as np
import torch
from torch import nn

from a2pr_core.data.dataset import ObservationNormalizer
from a2pr_core.nets import TwinQ


class Policy:
    """Deterministic actor ``pi(s)`` and critic estimate ``Q1(s, a)`` on raw observations."""

    def __init__(
        self,
        actor: nn.Module,
        critic: nn.Module | None,
        normalizer: ObservationNormalizer,
        device: torch.device | str = "cpu",
        reward_scale: float = 1.0,
    ) -> None:
        self.device = torch.device(device)
        # The critic learned rewards times this (Algorithm.reward_scale): estimates are divided
        # by it, so that they are in the units of the returns they are compared with.
        self.reward_scale = float(reward_scale)
        self.actor = actor.to(self.device).eval()
        # Every algorithm's critic is a TwinQ (a2pr_core.algos.base.Algorithm.critic).
        self.critic = cast(TwinQ, critic.to(self.device).eval()) if critic is not None else None
        self.normalizer = normalizer
        self._mean = torch.as_tensor(normalizer.mean, device=self.device)
        self._scale = torch.as_tensor(normalizer.std + normalizer.eps, device=self.device)

    def _obs(self, obs: np.ndarray) -> torch.Tensor:
        t = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
        return (t - self._mean) / self._scale

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Actions for raw observations of shape (obs_dim,) or (B, obs_dim)."""
        single = np.ndim(obs) == 1
        x = self._obs(np.atleast_2d(obs))
        out = self.actor(x).cpu().numpy()
        return out[0] if single else out

    @torch.no_grad()
    def q_value(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """The critic's estimate Q1(s, a) (the critic the actor maximizes) in the dataset's
        reward units, shape (B,)."""
        if self.critic is None:
            raise ValueError("this policy has no critic (value estimates need one)")
        x = self._obs(np.atleast_2d(obs))
        a = torch.as_tensor(np.atleast_2d(np.asarray(act, dtype=np.float32)), device=self.device)
        q = self.critic.q1_value(x, a).squeeze(1)
        return (q if self.reward_scale == 1.0 else q / self.reward_scale).cpu().numpy()
