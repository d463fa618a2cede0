"""Algorithms: A2PR and the TD3+BC and IQL baselines, on shared networks and machinery."""

from __future__ import annotations

import torch

from a2pr_core.algos.a2pr import A2PR
from a2pr_core.algos.base import Algorithm
from a2pr_core.algos.iql import IQL
from a2pr_core.algos.sac import A2PRSAC
from a2pr_core.algos.td3 import TD3BC
from a2pr_core.config import AlgoConfig
from a2pr_core.torchutil import soft_update

ALGORITHM_CLASSES: dict[str, type[Algorithm]] = {"a2pr": A2PR, "td3bc": TD3BC, "iql": IQL, "a2pr_sac": A2PRSAC}


def build_algorithm(
    algo: str, config: AlgoConfig, obs_dim: int, act_dim: int, max_action: float, device: torch.device | str, seed: int
) -> Algorithm:
    return ALGORITHM_CLASSES[algo](config, obs_dim, act_dim, max_action, torch.device(device), seed)


__all__ = ["A2PR", "A2PRSAC", "IQL", "TD3BC", "ALGORITHM_CLASSES", "Algorithm", "build_algorithm", "soft_update"]
