"""What every algorithm shares: seeded construction, Adam, optimizer steps that touch only
the stepped network's gradients, soft target updates, and a flat tensor state for checkpoints."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable, Sequence
from typing import Any, cast

import torch
from torch import nn

from a2pr_core.data.dataset import Batch, Dataset
from a2pr_core.nets import VAE, TwinQ

_INIT_LOCK = threading.Lock()

Metrics = dict[str, torch.Tensor]


def seeded_init(seed: int, build: Callable[[], dict[str, nn.Module]]) -> dict[str, nn.Module]:
    """Build modules with torch's global RNG seeded to ``seed`` without disturbing it for other
    threads (several runs may be built concurrently in the learner service)."""
    with _INIT_LOCK, torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build()


def make_adam(params: Sequence[nn.Parameter], lr: float, device: torch.device) -> torch.optim.Adam:
    """Adam with the fused kernel where the device has one (CPU and CUDA in torch >= 2.4)."""
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, ValueError):
        return torch.optim.Adam(params, lr=lr, foreach=device.type != "cpu")


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """``target <- tau * source + (1 - tau) * target`` for every parameter."""
    t_params: list[torch.Tensor] = list(target.parameters())
    s_params: list[torch.Tensor] = list(source.parameters())
    torch._foreach_mul_(t_params, 1.0 - tau)
    torch._foreach_add_(t_params, s_params, alpha=tau)


def optimizer_step(optimizer: torch.optim.Optimizer, params: Sequence[torch.Tensor], loss: torch.Tensor) -> None:
    """Step ``optimizer`` on the gradient of ``loss`` w.r.t. ``params`` only.

    ``autograd.grad`` computes no gradient for the other networks the loss passes through
    (critics under the actor loss), which the official code computes and throws away.
    """
    if loss.dim():
        loss = loss.sum()  # stacked seeds: one loss per seed, each seed's gradient is its own
    apply_gradients(optimizer, params, torch.autograd.grad(loss, params))


def apply_gradients(
    optimizer: torch.optim.Optimizer, params: Sequence[torch.Tensor], grads: Sequence[torch.Tensor]
) -> None:
    """``optimizer.step()`` with ``grads`` as the gradients of ``params`` (its only group).

    For a fused Adam whose state exists, this is the kernel ``Adam.step`` ends in
    (``torch._fused_adam_`` after incrementing the step counters), called directly: the same
    update without ``Adam.step``'s per-call Python bookkeeping (~0.3 ms a call on a CPU). Any
    other optimizer, and the first step (which creates the state), go through ``step()``.
    """
    group = optimizer.param_groups[0]
    state = optimizer.state
    if (
        isinstance(optimizer, torch.optim.Adam)
        and group.get("fused")
        and len(optimizer.param_groups) == 1
        and not group["amsgrad"]
        and not group["maximize"]
        and not group.get("decoupled_weight_decay", False)
        and not isinstance(group["lr"], torch.Tensor)
        and all(p in state for p in params)
    ):
        states = [state[p] for p in params]
        steps = [st["step"] for st in states]
        torch._foreach_add_(steps, 1)
        beta1, beta2 = group["betas"]
        torch._fused_adam_(
            list(params),
            list(grads),
            [st["exp_avg"] for st in states],
            [st["exp_avg_sq"] for st in states],
            [],
            steps,
            amsgrad=False,
            lr=group["lr"],
            beta1=beta1,
            beta2=beta2,
            weight_decay=group["weight_decay"],
            eps=group["eps"],
            maximize=False,
            grad_scale=None,
            found_inf=None,
        )
        return
    for p, g in zip(params, grads):
        p.grad = g
    optimizer.step()
    for p in params:
        p.grad = None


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
