"""Small torch helpers every trainer shares (the offline algorithms and the dataset factory's
SAC): seeded construction, Adam, optimizer steps that touch only the stepped network's
gradients, and soft target updates. Imports torch only, so any layer may use it."""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence

import torch
from torch import nn

_INIT_LOCK = threading.Lock()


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
