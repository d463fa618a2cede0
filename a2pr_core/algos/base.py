"""What every algorithm shares: networks and their optimizers by name, one generator for every
random draw, and a flat tensor state for checkpoints. The torch helpers it builds on (seeded
construction, Adam, optimizer steps, soft updates) are in ``a2pr_core.torchutil``."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, cast

import torch
from torch import nn

from a2pr_core.data.dataset import Batch, Dataset
from a2pr_core.nets import VAE, TwinQ
from a2pr_core.torchutil import make_adam
from a2pr_core.torchutil import seeded_init as seeded_init  # still importable from here (tests use it)

Metrics = dict[str, torch.Tensor]


class Algorithm:
    """Base of A2PR, TD3+BC and IQL.

    Subclasses build ``self.networks`` (name -> module), ``self.optimizers`` (name -> optimizer,
    named after the network it steps) and implement ``update``. All randomness (batch indices,
    noise, VAE samples) comes from ``self.generator``, so a run is reproducible from its seed and
    its checkpoint.
    """

    name: str = ""

    def __init__(
        self, config: Any, obs_dim: int, act_dim: int, max_action: float, device: torch.device, seed: int
    ) -> None:
        self.config = config
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.max_action = float(max_action)
        self.device = device
        self.seed = seed
        self.generator = torch.Generator(device=device)
        self.generator.manual_seed(seed)
        self.total_it = 0
        # What the critics' rewards are in units of the dataset's: Q / reward_scale is in the
        # dataset's units (IQL rescales locomotion rewards; every other algorithm leaves them).
        self.reward_scale = 1.0
        self.networks: dict[str, nn.Module] = {}
        self.optimizers: dict[str, torch.optim.Optimizer] = {}

    # -- construction helpers -------------------------------------------------------------
    def _install(self, networks: dict[str, nn.Module], lrs: dict[str, float]) -> None:
        self.networks = {k: m.to(self.device) for k, m in networks.items()}
        self._params = {k: list(m.parameters()) for k, m in self.networks.items()}
        for name, lr in lrs.items():
            self.optimizers[name] = make_adam(self._params[name], lr, self.device)
        for name, module in self.networks.items():
            if name.endswith("_target"):
                module.requires_grad_(False)

    def params(self, name: str) -> list[nn.Parameter]:
        """The parameters of network ``name`` (a cached list: loading copies into them in place)."""
        return self._params[name]

    def randn(self, shape: Iterable[int]) -> torch.Tensor:
        return torch.randn(tuple(shape), generator=self.generator, device=self.device)

    # -- the algorithm ----------------------------------------------------------------------
    def prepare(self, dataset: Dataset, env_id: str, steps: int) -> None:
        """Called once by the trainer before the first step, with the dataset, the task's
        environment and the run's length: what an algorithm takes from them (IQL: its reward
        scale and its actor's learning-rate schedule). Default: nothing."""

    def update(self, batch: Batch) -> Metrics:
        """One gradient step. Returns detached scalar tensors (never synced here)."""
        raise NotImplementedError

    @property
    def actor(self) -> nn.Module:
        return self.networks["actor"]

    @property
    def critic(self) -> TwinQ:
        return cast(TwinQ, self.networks["critic"])  # every algorithm's critic is a TwinQ

    @property
    def vae(self) -> VAE:
        """EPBL's behavior VAE (A2PR and A2PR-SAC with ``use_epbl``)."""
        return cast(VAE, self.networks["vae"])

    # -- state ------------------------------------------------------------------------------
    def train_state(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        """Everything needed to resume: tensors (networks, optimizer moments, RNG state) and
        JSON-ready metadata (step counter, optimizer hyperparameters)."""
        tensors: dict[str, torch.Tensor] = {}
        for name, module in self.networks.items():
            for key, value in module.state_dict().items():
                tensors[f"net.{name}.{key}"] = value
        opt_meta: dict[str, Any] = {}
        for name, opt in self.optimizers.items():
            sd = opt.state_dict()
            for idx, state in sd["state"].items():
                for key, value in state.items():
                    tensors[f"opt.{name}.{idx}.{key}"] = torch.as_tensor(value)
            opt_meta[name] = sd["param_groups"]
        tensors["rng.generator"] = self.generator.get_state()
        return tensors, {"total_it": self.total_it, "optimizers": opt_meta, "reward_scale": self.reward_scale}

    def load_train_state(
        self, tensors: dict[str, torch.Tensor], meta: dict[str, Any], networks_only: bool = False
    ) -> None:
        for name, module in self.networks.items():
            prefix = f"net.{name}."
            sd = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
            if not sd:
                continue
            module.load_state_dict(sd)
        # Checkpoints written before rewards could be rescaled trained on the dataset's own.
        self.reward_scale = float(meta.get("reward_scale", 1.0))
        if networks_only:
            return
        for name, opt in self.optimizers.items():
            prefix = f"opt.{name}."
            state: dict[int, dict[str, torch.Tensor]] = {}
            for k, v in tensors.items():
                if k.startswith(prefix):
                    idx, key = k[len(prefix) :].split(".", 1)
                    state.setdefault(int(idx), {})[key] = v
            opt.load_state_dict({"state": state, "param_groups": meta["optimizers"][name]})
        self.generator.set_state(tensors["rng.generator"].cpu())
        self.total_it = int(meta["total_it"])
