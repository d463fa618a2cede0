"""Networks shared by every algorithm (docs/algorithm.md section 1). ReLU everywhere."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


class MLP(nn.Sequential):
    """Linear-ReLU stack, laid out as ``nn.Sequential(Linear, ReLU, ..., Linear)`` (its state-dict
    keys ``0.weight``, ``2.weight``, ... are part of the checkpoint format).

    The forward pass calls ``F.linear`` and an in-place ReLU directly instead of each submodule:
    the same arithmetic, without a module call and a fresh activation tensor per layer.
    """

    def __init__(self, *layers: nn.Module) -> None:
        super().__init__(*layers)
        self._linears = [m for m in self if isinstance(m, nn.Linear)]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self._linears) - 1
        for i, layer in enumerate(self._linears):
            x = F.linear(x, layer.weight, layer.bias)
            if i < last:
                x = torch.relu_(x)
        return x


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int) -> MLP:
    """Linear-ReLU stack: in -> hidden[0] -> ... -> hidden[-1] -> out (no output activation)."""
    layers: list[nn.Module] = []
    prev = in_dim
    for width in hidden:
        layers += [nn.Linear(prev, width), nn.ReLU()]
        prev = width
    layers.append(nn.Linear(prev, out_dim))
    return MLP(*layers)


@dataclass(frozen=True)
class ArchSpec:
    """Hidden-layer widths of each network."""

    actor: tuple[int, ...]
    critic: tuple[int, ...]
    value: tuple[int, ...]
    vae: tuple[int, ...]


ARCHS: dict[str, ArchSpec] = {
    # The authors' code: actor 3x256, each critic and V 4x256, VAE 750-750.
    "official": ArchSpec((256, 256, 256), (256, 256, 256, 256), (256, 256, 256, 256), (750, 750)),
    # The paper's hyperparameter table: actor 2 hidden layers, Q and V 3 (no VAE size given:
    # the code's 750-750).
    "paper": ArchSpec((256, 256), (256, 256, 256), (256, 256, 256), (750, 750)),
    # TD3+BC and IQL as published: 256-256 everywhere.
    "baseline": ArchSpec((256, 256), (256, 256), (256, 256), (750, 750)),
}


class Actor(nn.Module):
    """Deterministic policy ``max_action * tanh(f(s))``."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], max_action: float) -> None:
        super().__init__()
        self.net = mlp(obs_dim, hidden, act_dim)
        self.max_action = float(max_action)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.max_action * torch.tanh(self.net(obs))


class GaussianActor(nn.Module):
    """IQL's Gym-MuJoCo policy: ``N(max_action * tanh(mu(s)), diag(exp(log_std)^2))`` with a
    learned state-independent ``log_std`` clipped to ``[log_std_min, log_std_max]`` and no tanh
    change of variables (the IQL authors' ``NormalTanhPolicy`` with ``state_dependent_std=False``,
    ``tanh_squash_distribution=False``, ``log_std_min=-5``; their ``LOG_STD_MAX`` is 2).

    ``forward`` is the distribution's mean, the action evaluation takes (the authors sample at
    temperature 0), so ``Policy`` and the evaluators act with it as with a deterministic actor.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int],
        max_action: float,
        log_std_min: float = -5.0,
        log_std_max: float = 2.0,
    ) -> None:
        super().__init__()
        self.net = mlp(obs_dim, hidden, act_dim)
        self.log_std = nn.Parameter(torch.zeros(act_dim))
        self.max_action = float(max_action)
        self.log_std_min, self.log_std_max = float(log_std_min), float(log_std_max)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.max_action * torch.tanh(self.net(obs))

    def log_prob(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """``log N(act; mean(obs), std^2)`` summed over the action dimensions, shape ``(..., 1)``."""
        log_std = self.log_std.clamp(self.log_std_min, self.log_std_max)
        z = (act - self(obs)) * torch.exp(-log_std)
        return (-0.5 * z.square() - log_std - 0.5 * math.log(2 * math.pi)).sum(dim=-1, keepdim=True)


@torch.no_grad()
def orthogonal_init_(module: nn.Module, gain: float = math.sqrt(2.0)) -> nn.Module:
    """Every ``nn.Linear`` of ``module``: orthogonal weights of ``gain``, zero biases (the IQL
    authors' flax ``default_init``, ``orthogonal(sqrt(2))``, on every dense layer, output layers
    included). Draws from torch's global generator (``seeded_init`` seeds it)."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.orthogonal_(m.weight, gain=gain)
            nn.init.zeros_(m.bias)
    return module


class TwinQ(nn.Module):
    """Two independent critics Q1, Q2 over ``concat(s, a)``."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int]) -> None:
        super().__init__()
        self.q1 = mlp(obs_dim + act_dim, hidden, 1)
        self.q2 = mlp(obs_dim + act_dim, hidden, 1)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        sa = torch.cat([obs, act], dim=1)
        return self.q1(sa), self.q2(sa)

    def q1_value(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.q1(torch.cat([obs, act], dim=1))


class ValueNet(nn.Module):
    """State value V(s)."""

    def __init__(self, obs_dim: int, hidden: Sequence[int]) -> None:
        super().__init__()
        self.net = mlp(obs_dim, hidden, 1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


class VAE(nn.Module):
    """Conditional VAE over actions (BCQ's, as in the A2PR code): encoder (s, a) -> 750 -> 750 ->
    (mean, log_std), log_std clamped to [-4, 15]; decoder (s, z) -> 750 -> 750 -> a with
    ``max_action * tanh``. Latent size ``2 * act_dim``."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], max_action: float) -> None:
        super().__init__()
        self.latent_dim = 2 * act_dim
        self.encoder = mlp(obs_dim + act_dim, hidden[:-1], hidden[-1])
        self.mean = nn.Linear(hidden[-1], self.latent_dim)
        self.log_std = nn.Linear(hidden[-1], self.latent_dim)
        self.decoder = mlp(obs_dim + self.latent_dim, hidden, act_dim)
        self.max_action = float(max_action)

    def forward(
        self, obs: torch.Tensor, act: torch.Tensor, eps: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Reconstruct ``act``: returns (recon, mean, std) with ``z = mean + std * eps``."""
        h = torch.relu_(self.encoder(torch.cat([obs, act], dim=1)))
        mean = self.mean(h)
        std = self.log_std(h).clamp(-4.0, 15.0).exp()
        return self.decode(obs, mean + std * eps), mean, std

    def decode(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.max_action * torch.tanh(self.decoder(torch.cat([obs, z], dim=1)))
