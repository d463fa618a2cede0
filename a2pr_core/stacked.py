"""Several independent seeds trained in one process, their parameters stacked.

Seed ``i``'s networks become slices ``[i]`` of stacked weights of shape ``(S, in, out)`` (the
twin critics ``(2S, in, out)``: all Q1s, then all Q2s, so that Q1 alone is a contiguous slice),
and every layer is one ``torch.baddbmm`` over the
leading dimension. The algorithm's own ``update`` (A2PR, TD3+BC, IQL) runs unchanged on these
stacked networks: the losses reduce over each seed's batch (``losses.batch_mean``) and sum over
seeds, so each seed's gradient is exactly its own loss's gradient; Adam is elementwise, so one
fused Adam over the stacked tensors is S independent Adams. Every random draw (batch indices,
target-policy noise, VAE latents) comes from that seed's own generator in the single-seed order,
so seed ``i`` reproduces, to float rounding, the run one would get training seed ``i`` alone.

``export()`` writes the stacked weights, Adam moments and step counters back into the per-seed
``Algorithm`` objects, whose checkpoints are ordinary single-seed checkpoints.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, cast

import torch
from torch import nn

from a2pr_core.algos.base import Algorithm, Metrics
from a2pr_core.data.dataset import Batch, TransitionBuffer
from a2pr_core.nets import MLP, VAE, Actor, TwinQ, ValueNet
from a2pr_core.torchutil import make_adam

# (seed, source parameter, kind): kind "w" is an nn.Linear weight (stored transposed), "b" a bias.
Source = tuple[int, torch.Tensor, str]  # (seed, that seed's parameter, "w" or "b")


class StackedMLP(nn.Module):
    """``E`` MLPs of one shape: weights ``(E, in, out)``, biases ``(E, 1, out)``."""

    def __init__(self, mlps: Sequence[MLP], seeds: Sequence[int]) -> None:
        super().__init__()
        layers = [[m for m in mlp if isinstance(m, nn.Linear)] for mlp in mlps]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        self.sources: list[tuple[nn.Parameter, list[Source]]] = []
        for j in range(len(layers[0])):
            col = [ls[j] for ls in layers]
            w = nn.Parameter(torch.stack([lin.weight.detach().T for lin in col]).contiguous())
            b = nn.Parameter(torch.stack([lin.bias.detach()[None] for lin in col]).contiguous())
            self.weights.append(w)
            self.biases.append(b)
            self.sources.append((w, [(s, lin.weight, "w") for s, lin in zip(seeds, col)]))
            self.sources.append((b, [(s, lin.bias, "b") for s, lin in zip(seeds, col)]))

    def forward(self, x: torch.Tensor, first: int | None = None) -> torch.Tensor:
        """``x`` is ``(E, B, in)``; with ``first`` set, only the first ``first`` MLPs run (a
        contiguous slice of the weights, no copy) and ``x`` has ``first`` rows."""
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            if first is not None:
                w, b = w[:first], b[:first]
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = torch.relu_(x)
        return x


class StackedActor(nn.Module):
    def __init__(self, actors: Sequence[Actor], seeds: Sequence[int]) -> None:
        super().__init__()
        self.net = StackedMLP([a.net for a in actors], seeds)
        self.max_action = actors[0].max_action
        self.sources = self.net.sources

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.max_action * torch.tanh(self.net(obs))


class StackedTwinQ(nn.Module):
    """All seeds' Q1 and Q2 as one ``(2S, ...)`` stack (Q1s first): both critics of all seeds in
    one matmul per layer."""

    def __init__(self, twins: Sequence[TwinQ], seeds: Sequence[int]) -> None:
        super().__init__()
        self.n = len(twins)
        self.net = StackedMLP([t.q1 for t in twins] + [t.q2 for t in twins], list(seeds) + list(seeds))
        self.sources = self.net.sources

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        sa = torch.cat([obs, act], dim=-1)
        n, b, d = sa.shape
        q = self.net(sa.expand(2, n, b, d).reshape(2 * n, b, d))
        return q[:n], q[n:]

    def q1_value(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, act], dim=-1), first=self.n)


class StackedValue(nn.Module):
    def __init__(self, values: Sequence[ValueNet], seeds: Sequence[int]) -> None:
        super().__init__()
        self.net = StackedMLP([v.net for v in values], seeds)
        self.sources = self.net.sources

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


class StackedVAE(nn.Module):
    """``nets.VAE`` over stacked weights (same forward, same clamp, same latent draw)."""

    def __init__(self, vaes: Sequence[VAE], seeds: Sequence[int]) -> None:
        super().__init__()
        self.latent_dim = vaes[0].latent_dim
        self.max_action = vaes[0].max_action
        self.encoder = StackedMLP([v.encoder for v in vaes], seeds)
        self.mean = StackedMLP([MLP(v.mean) for v in vaes], seeds)
        self.log_std = StackedMLP([MLP(v.log_std) for v in vaes], seeds)
        self.decoder = StackedMLP([v.decoder for v in vaes], seeds)
        # Source order follows VAE.parameters(): encoder, mean, log_std, decoder.
        self.sources = self.encoder.sources + self.mean.sources + self.log_std.sources + self.decoder.sources

    def forward(
        self, obs: torch.Tensor, act: torch.Tensor, eps: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        h = torch.relu_(self.encoder(torch.cat([obs, act], dim=-1)))
        mean = self.mean(h)
        std = self.log_std(h).clamp(-4.0, 15.0).exp()
        return self.decode(obs, mean + std * eps), mean, std

    def decode(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.max_action * torch.tanh(self.decoder(torch.cat([obs, z], dim=-1)))


_STACKERS: dict[type, type] = {Actor: StackedActor, TwinQ: StackedTwinQ, ValueNet: StackedValue, VAE: StackedVAE}
SUPPORTED = ("a2pr", "td3bc", "iql")


def _stack(modules: Sequence[nn.Module], seeds: Sequence[int]) -> nn.Module:
    kind = type(modules[0])
    if kind not in _STACKERS or any(type(m) is not kind for m in modules):
        raise ValueError(f"cannot stack networks of type {kind.__name__}")
    return _STACKERS[kind](modules, seeds)


class _StackedDraws:
    """Mixin for the stacked copy of an algorithm class: ``randn(shape)`` draws each seed's
    ``shape`` from that seed's generator, in seed order, and stacks them to ``(S, *shape)``."""

    generators: list[torch.Generator]
    device: torch.device

    def randn(self, shape: Any) -> torch.Tensor:
        return torch.stack([torch.randn(tuple(shape), generator=g, device=self.device) for g in self.generators])


_CLASSES: dict[type, type] = {}


def _stacked_class(cls: type[Algorithm]) -> type[Algorithm]:
    if cls not in _CLASSES:
        _CLASSES[cls] = type(f"Stacked{cls.__name__}", (_StackedDraws, cls), {})
    return _CLASSES[cls]


class StackedAlgorithm:
    """S same-config algorithms (different seeds) stepped together; see the module docstring."""

    def __init__(self, algorithms: Sequence[Algorithm]) -> None:
        if not algorithms:
            raise ValueError("algorithms: expected at least one")
        first = algorithms[0]
        if first.name not in SUPPORTED:
            raise ValueError(f"algo: stacked seeds support {list(SUPPORTED)}, not {first.name!r}")
        if first.name == "iql" and first.config.variant != "deterministic":
            # Its Gaussian actor (a log-std vector beside the MLP) and the actor's learning-rate
            # schedule have no stacked form yet.
            raise ValueError("algo: stacked seeds support IQL's variant 'deterministic' only, not 'authors'")
        for alg in algorithms[1:]:
            if type(alg) is not type(first) or alg.config != first.config:
                raise ValueError("algorithms: every stacked seed needs the same algorithm and config")
            if alg.total_it != first.total_it:
                raise ValueError(
                    f"algorithms: every seed must be at the same step, got {[a.total_it for a in algorithms]}"
                )
        self.algorithms = list(algorithms)
        self.seeds = [a.seed for a in algorithms]
        idx = list(range(len(algorithms)))
        cls = _stacked_class(type(first))
        t = cls.__new__(cls)
        Algorithm.__init__(t, first.config, first.obs_dim, first.act_dim, first.max_action, first.device, first.seed)
        # t is an instance of (_StackedDraws, the algorithm's class): its draws come from every seed.
        cast(_StackedDraws, t).generators = [a.generator for a in algorithms]
        t.total_it = first.total_it
        # What ``prepare`` took from the run (the same dataset and length for every seed).
        t.reward_scale = first.reward_scale
        if hasattr(first, "schedule_steps"):
            t.schedule_steps = first.schedule_steps  # type: ignore[attr-defined]
        t.networks = {name: _stack([a.networks[name] for a in algorithms], idx) for name in first.networks}
        t._params = {name: list(m.parameters()) for name, m in t.networks.items()}
        for name, opt in first.optimizers.items():
            t.optimizers[name] = make_adam(t._params[name], opt.param_groups[0]["lr"], first.device)
        for name, module in t.networks.items():
            if name.endswith("_target"):
                module.requires_grad_(False)
        self.template = t
        self._load_optimizer_state()

    @property
    def config(self) -> Any:
        return self.template.config

    @property
    def total_it(self) -> int:
        return self.template.total_it

    def sample(self, buffer: TransitionBuffer) -> Batch:
        """One batch per seed, each drawn with that seed's generator (as ``buffer.sample``)."""
        b = self.config.batch_size
        idx = torch.stack(
            [torch.randint(0, buffer.size, (b,), device=buffer.device, generator=a.generator) for a in self.algorithms]
        )
        return buffer.gather(idx)

    def update(self, batch: Batch) -> Metrics:
        """One gradient step of every seed; metrics are ``(S,)`` tensors (seed i at index i)."""
        return self.template.update(batch)

    # -- moving state between the stack and the per-seed algorithms --------------------------
    def _sources(self, name: str) -> list[tuple[nn.Parameter, list[Source]]]:
        return self.template.networks[name].sources  # type: ignore[return-value]  # every stacked network has .sources

    @staticmethod
    def _unstack(x: torch.Tensor, kind: str) -> torch.Tensor:
        return x.T if kind == "w" else x[0]

    @staticmethod
    def _restack(xs: list[torch.Tensor], kind: str) -> torch.Tensor:
        return torch.stack([x.T if kind == "w" else x[None] for x in xs]).contiguous()

    def _load_optimizer_state(self) -> None:
        """Pack the per-seed Adam state into the stacked optimizers (when resuming)."""
        for name, opt in self.template.optimizers.items():
            for stacked, sources in self._sources(name):
                found = [self.algorithms[s].optimizers[name].state.get(p) for s, p, _ in sources]
                states = [st for st in found if st]
                if len(states) < len(found):
                    continue
                kind = sources[0][2]
                opt.state[stacked] = {
                    "step": states[0]["step"].clone(),
                    "exp_avg": self._restack([st["exp_avg"] for st in states], kind),
                    "exp_avg_sq": self._restack([st["exp_avg_sq"] for st in states], kind),
                }

    @torch.no_grad()
    def export(self) -> list[Algorithm]:
        """Write weights, Adam state and step counters back into the per-seed algorithms."""
        t = self.template
        for name in t.networks:
            for stacked, sources in self._sources(name):
                for e, (_, p, kind) in enumerate(sources):
                    p.copy_(self._unstack(stacked[e], kind))
        for name, opt in t.optimizers.items():
            for stacked, sources in self._sources(name):
                st = opt.state.get(stacked)
                if not st:
                    continue
                for e, (s, p, kind) in enumerate(sources):
                    self.algorithms[s].optimizers[name].state[p] = {
                        "step": st["step"].clone(),
                        "exp_avg": self._unstack(st["exp_avg"][e], kind).clone(),
                        "exp_avg_sq": self._unstack(st["exp_avg_sq"][e], kind).clone(),
                    }
        for alg in self.algorithms:
            alg.total_it = t.total_it
        return self.algorithms


def split_metrics(metrics: Metrics, n: int) -> list[Metrics]:
    """``(S,)`` metric tensors -> one dict of scalar tensors per seed."""
    return [{k: v[i] for k, v in metrics.items()} for i in range(n)]
