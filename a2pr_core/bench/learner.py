"""Learner and dataset benchmarks behind ``a2pr bench`` (figures only; nothing here is asserted).

Every rate is measured twice: per wall-clock second and per CPU second of this process. On a
shared machine the wall figure moves with the neighbours' load while the CPU figure (and every
ratio of two figures measured in the same process with the same threads) stays put. The
utilization ratio divides the algorithm's matmul FLOPs, counted analytically from the layer
shapes, by the rate of one large float32 matmul (256x750 @ 750x750) measured in the same process
at the run's matmul precision (``--matmul-precision``; a reduced-precision run also records the
exact float32 rate, ``matmul_256x750x750_highest``).
"""

from __future__ import annotations

import gc
import json
import resource
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from a2pr_core.algos import Algorithm, build_algorithm
from a2pr_core.config import A2PRConfig, AlgoConfig, IQLConfig, resolve_algo_config
from a2pr_core.data.dataset import Dataset, ObservationNormalizer, TransitionBuffer
from a2pr_core.nets import ARCHS

# Hopper shapes (the reference machine figures are for Hopper).
OBS_DIM, ACT_DIM, MAX_ACTION = 11, 3, 1.0

# name -> (algorithm, overrides)
CASES: dict[str, tuple[str, dict[str, Any]]] = {
    "a2pr-official": ("a2pr", {}),
    "a2pr-paper-arch": ("a2pr", {"arch": "paper"}),
    "a2pr-paper": ("a2pr", {"arch": "paper", "variant": "paper"}),
    "td3bc": ("td3bc", {}),
    "iql": ("iql", {}),
}


# ---------------------------------------------------------------------------------------------
# Clocks


@dataclass
class Timing:
    """Iterations over an interval, in wall and CPU seconds."""

    iterations: int
    wall_s: float
    cpu_s: float

    @property
    def per_wall_s(self) -> float:
        return self.iterations / max(self.wall_s, 1e-12)

    @property
    def per_cpu_s(self) -> float:
        return self.iterations / max(self.cpu_s, 1e-12)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_loop(fn: Callable[[], Any], device: torch.device, seconds: float, warmup: int, min_iters: int = 3) -> Timing:
    """Run ``fn`` ``warmup`` times, then as often as fits in ``seconds`` (at least ``min_iters``)."""
    for _ in range(warmup):
        fn()
    _sync(device)
    w0, c0, n = time.perf_counter(), time.process_time(), 0
    while n < min_iters or time.perf_counter() - w0 < seconds:
        fn()
        n += 1
        if device.type == "cuda" and n % 50 == 0:
            _sync(device)
    _sync(device)
    return Timing(n, time.perf_counter() - w0, time.process_time() - c0)


def matmul_rate(device: torch.device, seconds: float = 1.0) -> dict[str, float]:
    """GFLOP/s of a 256x750 @ 750x750 float32 matmul (the VAE's big layer) with the current threads."""
    a = torch.randn(256, 750, device=device)
    w = torch.randn(750, 750, device=device)
    out = torch.empty(256, 750, device=device)
    flops = 2 * 256 * 750 * 750
    t = time_loop(lambda: torch.mm(a, w, out=out), device, seconds, warmup=10)
    return {"gflops_per_wall_s": flops * t.per_wall_s / 1e9, "gflops_per_cpu_s": flops * t.per_cpu_s / 1e9}


# ---------------------------------------------------------------------------------------------
# FLOPs from layer shapes


def _layers(in_dim: int, hidden: Sequence[int], out_dim: int) -> list[tuple[int, int]]:
    dims = [in_dim, *hidden, out_dim]
    return list(zip(dims[:-1], dims[1:]))


class _Net:
    """Matmul FLOPs of one MLP at batch size B: forward, weight gradients, input gradients."""

    def __init__(self, layers: list[tuple[int, int]], batch: int) -> None:
        self.layers, self.b = layers, batch

    def fwd(self) -> int:
        return sum(2 * self.b * i * o for i, o in self.layers)

    def grad_w(self) -> int:
        return self.fwd()

    def grad_x(self, first: bool) -> int:
        """Input gradients of every layer; of the first one too when ``first``."""
        layers = self.layers if first else self.layers[1:]
        return sum(2 * self.b * i * o for i, o in layers)

    def train(self) -> int:
        """Forward and backward of a network stepped on its own loss (no gradient to its input)."""
        return self.fwd() + self.grad_w() + self.grad_x(first=False)

    def through(self) -> int:
        """Forward and backward to the input only (a frozen network on the actor's path)."""
        return self.fwd() + self.grad_x(first=True)


def step_flops(algo: str, cfg: AlgoConfig, obs_dim: int, act_dim: int) -> float:
    """Matmul FLOPs of one gradient step (the delayed actor step averaged over ``policy_freq``)."""
    b = cfg.batch_size
    arch = ARCHS[getattr(cfg, "arch", "baseline")] if algo == "a2pr" else ARCHS["baseline"]
    actor = _Net(_layers(obs_dim, arch.actor, act_dim), b)
    q = _Net(_layers(obs_dim + act_dim, arch.critic, 1), b)  # one critic
    v = _Net(_layers(obs_dim, arch.value, 1), b)
    if algo == "iql":
        # Target critics on (s, a), V(s'), V train, twin critics train, actor train.
        return float(2 * q.fwd() + v.fwd() + v.train() + 2 * q.train() + actor.train())
    assert not isinstance(cfg, IQLConfig)  # IQL returned above; the TD3 family has policy_freq
    policy_freq = cfg.policy_freq
    # Every step: target actor on s', target critics, twin critics trained.
    every = actor.fwd() + 2 * q.fwd() + 2 * q.train()
    delayed = actor.train() + q.through()  # pi(s), Q1(s, pi) back to pi
    if algo == "a2pr":
        latent = 2 * act_dim
        h = arch.vae
        enc = _Net(_layers(obs_dim + act_dim, h[:-1], h[-1]) + [(h[-1], 2 * latent)], b)  # mean and log_std
        dec = _Net(_layers(obs_dim + latent, h, act_dim), b)
        every += 2 * q.fwd() + v.train() + q.fwd()  # V target (2 heads), V, A(s, a) = Q1 - V
        assert isinstance(cfg, A2PRConfig)
        if cfg.use_epbl:
            # VAE trained on (s, a): the decoder's input (z) needs its gradient too.
            every += enc.train() + dec.fwd() + dec.grad_w() + dec.grad_x(first=True)
            if cfg.variant == "official":
                delayed += enc.through() + dec.through() + q.fwd()  # VAE(s, pi) kept on the graph, Q1(s, a_vae)
            else:
                delayed += dec.fwd() + q.fwd()  # a_hat = D(s, z), Q1(s, a_hat)
    return float(every + delayed / policy_freq)


def counted_flops(alg: Algorithm, buffer: TransitionBuffer, steps: int) -> float:
    """FLOPs per step as torch's FlopCounterMode sees the executed update (a cross-check)."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        for _ in range(steps):
            alg.update(buffer.sample(alg.config.batch_size, alg.generator))
    return counter.get_total_flops() / steps


# ---------------------------------------------------------------------------------------------
# Synthetic data


def synthetic_dataset(n: int, obs_dim: int = OBS_DIM, act_dim: int = ACT_DIM, seed: int = 0) -> Dataset:
    """``n`` random transitions with episodes of 1000 steps (speed only: the values are noise)."""
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((n, obs_dim), dtype=np.float32)
    timeouts = np.zeros(n, dtype=bool)
    timeouts[999::1000] = True
    return Dataset(
        observations=obs,
        actions=rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
        rewards=rng.standard_normal(n, dtype=np.float32),
        next_observations=np.roll(obs, -1, axis=0),
        terminals=rng.random(n) < 1e-3,
        timeouts=timeouts,
    )


def make_buffer(dataset: Dataset, device: torch.device) -> TransitionBuffer:
    return TransitionBuffer(dataset, ObservationNormalizer.from_observations(dataset.observations), device)


def _peak_rss_bytes() -> int:
    """This process's peak RSS: ``VmHWM`` (reset by exec, unlike ``ru_maxrss``, which a child
    inherits from its parent), else ``ru_maxrss``."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def _rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * resource.getpagesize()
    except OSError:
        return 0


def memory_probe(n: int, case: str, device: str) -> dict[str, int]:
    """Peak RSS of a fresh process holding an ``n``-transition dataset and stepping ``case`` 20
    times (the learner's footprint: the dataset as loaded, its device copy, the networks)."""
    call = f"_probe({int(n)}, {case!r}, {device!r})"
    code = f"import json; from a2pr_core.bench.learner import _probe; print(json.dumps({call}))"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def _probe(n: int, case: str, device: str) -> dict[str, int]:
    dev = torch.device(device)
    base = _peak_rss_bytes()
    dataset = synthetic_dataset(n)
    buffer = make_buffer(dataset, dev)
    algo, overrides = CASES[case]
    cfg = resolve_algo_config(algo, "hopper-medium", overrides)
    alg = build_algorithm(algo, cfg, OBS_DIM, ACT_DIM, MAX_ACTION, dev, 0)
    for _ in range(20):
        alg.update(buffer.sample(cfg.batch_size, alg.generator))
    _sync(dev)
    out = {"transitions": n, "peak_rss_bytes": _peak_rss_bytes(), "rss_after_imports_bytes": base}
    if dev.type == "cuda":
        out["peak_cuda_bytes"] = int(torch.cuda.max_memory_allocated(dev))
    return out


# ---------------------------------------------------------------------------------------------
# Training throughput


def train_rate(
    case: str,
    buffer: TransitionBuffer,
    device: torch.device,
    *,
    batch_size: int = 256,
    seconds: float = 5.0,
    warmup: int = 20,
    seed: int = 0,
) -> dict[str, Any]:
    """Steps/s of one seed: the Trainer's inner loop (sample, update) without logging."""
    algo, overrides = CASES[case]
    cfg = resolve_algo_config(algo, "hopper-medium", {**overrides, "batch_size": batch_size})
    alg = build_algorithm(algo, cfg, buffer.observations.shape[1], buffer.actions.shape[1], MAX_ACTION, device, seed)

    def step() -> None:
        alg.update(buffer.sample(batch_size, alg.generator))

    t = time_loop(step, device, seconds, warmup)
    flops = step_flops(algo, cfg, alg.obs_dim, alg.act_dim)
    return {
        "steps_per_s": t.per_wall_s,
        "steps_per_cpu_s": t.per_cpu_s,
        "steps": t.iterations,
        "gflop_per_step": flops / 1e9,
        "gflops_per_wall_s": flops * t.per_wall_s / 1e9,
        "gflops_per_cpu_s": flops * t.per_cpu_s / 1e9,
    }


def stacked_rate(
    case: str,
    buffer: TransitionBuffer,
    device: torch.device,
    seeds: Sequence[int],
    *,
    batch_size: int = 256,
    seconds: float = 5.0,
    warmup: int = 10,
) -> dict[str, Any]:
    """Steps/s of ``len(seeds)`` seeds trained stacked in one process (each step advances all)."""
    from a2pr_core.stacked import StackedAlgorithm

    algo, overrides = CASES[case]
    cfg = resolve_algo_config(algo, "hopper-medium", {**overrides, "batch_size": batch_size})
    algs = [
        build_algorithm(algo, cfg, buffer.observations.shape[1], buffer.actions.shape[1], MAX_ACTION, device, s)
        for s in seeds
    ]
    stacked = StackedAlgorithm(algs)

    def step() -> None:
        stacked.update(stacked.sample(buffer))

    t = time_loop(step, device, seconds, warmup)
    return {
        "seeds": len(seeds),
        "stacked_steps_per_s": t.per_wall_s,
        "stacked_steps_per_cpu_s": t.per_cpu_s,
        "seed_steps_per_s": t.per_wall_s * len(seeds),
        "seed_steps_per_cpu_s": t.per_cpu_s * len(seeds),
    }


def bench_train(
    *,
    device: str = "cpu",
    threads: int = 1,
    matmul_precision: str = "highest",
    seconds: float = 5.0,
    cases: Sequence[str] = tuple(CASES),
    batch_sizes: Sequence[int] = (256, 1024),
    dataset_sizes: Sequence[int] = (100_000, 2_000_000),
    seeds: int = 5,
    flop_counter: bool = True,
    log: Callable[[str], None] = lambda _msg: None,
) -> dict[str, Any]:
    """The figures of ``a2pr bench train`` as a JSON-ready dict."""
    from a2pr_core.precision import configure_matmul_precision
    from a2pr_core.threads import configure_threads

    configure_threads(threads)
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device: {device!r} requested but CUDA is not available")
    out: dict[str, Any] = {
        "device": str(dev),
        "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
        "threads": torch.get_num_threads(),
        "matmul_precision": matmul_precision,
        "torch": torch.__version__,
        "shapes": {"obs_dim": OBS_DIM, "act_dim": ACT_DIM},
        "seconds_per_figure": seconds,
    }
    log("matmul reference")
    if matmul_precision != "highest":
        # The float32 rate too, so that a reduced-precision run shows what it gained.
        configure_matmul_precision("highest")
        out["matmul_256x750x750_highest"] = matmul_rate(dev, max(1.0, seconds / 2))
    configure_matmul_precision(matmul_precision)
    ref = matmul_rate(dev, max(1.0, seconds / 2))
    out["matmul_256x750x750"] = ref
    small = make_buffer(synthetic_dataset(min(dataset_sizes)), dev)

    def utilization(r: dict[str, Any]) -> None:
        r["utilization_wall"] = r["gflops_per_wall_s"] / ref["gflops_per_wall_s"]
        r["utilization_cpu"] = r["gflops_per_cpu_s"] / ref["gflops_per_cpu_s"]

    algos: dict[str, Any] = {}
    for case in cases:
        log(f"train {case}")
        r = train_rate(case, small, dev, seconds=seconds)
        utilization(r)
        if flop_counter:
            algo, overrides = CASES[case]
            cfg = resolve_algo_config(algo, "hopper-medium", overrides)
            alg = build_algorithm(algo, cfg, OBS_DIM, ACT_DIM, MAX_ACTION, dev, 0)
            r["gflop_per_step_flop_counter"] = counted_flops(alg, small, 2 * getattr(cfg, "policy_freq", 1)) / 1e9
        algos[case] = r
    out["algorithms"] = algos

    main_case = cases[0] if cases else "a2pr-official"
    out["batch_size"] = {}
    for bs in batch_sizes:
        log(f"batch {bs}")
        r = train_rate(main_case, small, dev, batch_size=bs, seconds=seconds)
        utilization(r)
        r["samples_per_s"] = r["steps_per_s"] * bs
        out["batch_size"][str(bs)] = r
    out["batch_size_case"] = main_case

    # Sampling cost against dataset size: the sampler alone, and the full step on the largest.
    out["dataset_size"] = {}
    del small
    gc.collect()
    for n in dataset_sizes:
        log(f"dataset {n}")
        rss0 = _rss_bytes()
        buf = make_buffer(synthetic_dataset(n), dev)
        gen = torch.Generator(device=dev).manual_seed(0)
        sample = time_loop(lambda: buf.sample(256, gen), dev, max(0.5, seconds / 5), warmup=10)  # noqa: B023 (run here)
        r = train_rate(main_case, buf, dev, seconds=seconds)
        utilization(r)
        r.update(
            sample_per_s=sample.per_wall_s,
            sample_per_cpu_s=sample.per_cpu_s,
            buffer_bytes=int(
                sum(
                    t.numel() * t.element_size()
                    for t in (buf.observations, buf.next_observations, buf.actions, buf.rewards, buf.dones)
                )
            ),
            rss_growth_bytes=_rss_bytes() - rss0,
        )
        out["dataset_size"][str(n)] = r
        del buf
        gc.collect()
    log(f"learner memory with {max(dataset_sizes)} transitions (fresh process)")
    out["learner_memory"] = memory_probe(max(dataset_sizes), main_case, str(dev))

    if seeds > 1:
        log(f"{seeds} stacked seeds")
        buf = make_buffer(synthetic_dataset(min(dataset_sizes)), dev)
        stacked_cases = [c for c in ("a2pr-official", "td3bc") if c in cases] or [main_case]
        out["stacked"] = {}
        for case in stacked_cases:
            single = algos[case] if case in algos else train_rate(case, buf, dev, seconds=seconds)
            st = stacked_rate(case, buf, dev, list(range(seeds)), seconds=seconds)
            st["single_seed_steps_per_s"] = single["steps_per_s"]
            st["single_seed_steps_per_cpu_s"] = single["steps_per_cpu_s"]
            st["speedup_vs_sequential_wall"] = st["seed_steps_per_s"] / single["steps_per_s"]
            st["speedup_vs_sequential_cpu"] = st["seed_steps_per_cpu_s"] / single["steps_per_cpu_s"]
            out["stacked"][case] = st
    return out


# ---------------------------------------------------------------------------------------------
# Dataset generation


def denormal_counts(alg: Algorithm) -> dict[str, dict[str, int]]:
    """Per network: how many of its parameters and of its Adam moments are denormal floats."""
    tiny = torch.finfo(torch.float32).tiny

    def count(ts: Sequence[torch.Tensor]) -> int:
        return int(sum(int(((t != 0) & (t.abs() < tiny)).sum()) for t in ts if t.is_floating_point()))

    out: dict[str, dict[str, int]] = {}
    for name, module in alg.networks.items():
        params = list(module.parameters())
        row = {"parameters": sum(p.numel() for p in params), "denormal_parameters": count(params)}
        opt = alg.optimizers.get(name)
        if opt is not None:
            states = [opt.state[p] for p in params if p in opt.state]
            for key in ("exp_avg", "exp_avg_sq"):
                row[f"denormal_{key}"] = count([st[key] for st in states if key in st])
        out[name] = row
    return out


def bench_denormals(
    checkpoint: str | Path,
    steps: int = 2000,
    rounds: int = 2,
    data_dir: Path | None = None,
    log: Callable[[str], None] = lambda m: None,
) -> dict[str, Any]:
    """From a trained checkpoint, ``steps`` updates with and without flushing denormals
    (``precision.flushing_denormals``), each from the same state and the same random draws,
    alternated ``rounds`` times in this one process: steps per CPU second of each, their
    ratio, the starting state's denormal counts, and whether the two runs end with
    bit-identical parameters."""
    import copy

    from a2pr_core.checkpoint import load_checkpoint
    from a2pr_core.data import load_dataset
    from a2pr_core.precision import flushing_denormals

    ckpt = load_checkpoint(checkpoint)
    train = ckpt.train_config
    name = train.get("dataset") or train["task"]
    dataset = load_dataset(name, data_dir=data_dir, size=int(train.get("dataset_size") or 0) or None)
    buffer = TransitionBuffer(dataset, ckpt.normalizer, torch.device("cpu"))  # the run's own normalization
    batch = int(ckpt.algo_config.get("batch_size", 256))

    def run(flush: bool) -> tuple[Algorithm, float, bool]:
        alg = copy.deepcopy(ckpt.algorithm)
        with flushing_denormals(flush) as active:
            start = time.process_time()
            for _ in range(steps):
                alg.update(buffer.sample(batch, alg.generator))
            seconds = time.process_time() - start
        return alg, steps / seconds, active

    rates: dict[str, list[float]] = {"default": [], "flushed": []}
    identical, supported = True, True
    for r in range(rounds):
        log(f"round {r + 1}/{rounds}: {steps} updates without, then with flushing")
        a, rate_a, _ = run(False)
        b, rate_b, supported = run(True)
        rates["default"].append(rate_a)
        rates["flushed"].append(rate_b)
        for net in a.networks:
            for pa, pb in zip(a.networks[net].parameters(), b.networks[net].parameters()):
                identical &= bool(torch.equal(pa, pb))
    default, flushed = float(np.median(rates["default"])), float(np.median(rates["flushed"]))
    return {
        "checkpoint": str(checkpoint),
        "algo": ckpt.algo,
        "dataset": name,
        "step": int(ckpt.step),
        "updates_per_run": steps,
        "rounds": rounds,
        "flush_supported": supported,
        "steps_per_cpu_s": rates,
        "median_steps_per_cpu_s": {"default": default, "flushed": flushed},
        "speedup": flushed / default,
        "parameters_bit_identical": identical,
        "denormals_at_start": denormal_counts(ckpt.algorithm),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
    }


def bench_data(
    names: Sequence[str] = ("hopper-random", "hopper-medium", "maze"), size: int = 20_000, seed: int = 0
) -> dict[str, Any]:
    """Transitions/s of the dataset factory's in-memory generation, per dataset."""
    from a2pr_core.data.factory import catalog

    out: dict[str, Any] = {"size": size}
    for name in names:
        w0, c0 = time.perf_counter(), time.process_time()
        try:
            transitions, _meta = catalog.generate(name, size=size, seed=seed, progress=False)
        except ValueError as exc:  # e.g. a zoo policy that is not trained here
            out[name] = {"error": str(exc)}
            continue
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        out[name] = {
            "transitions": len(transitions),
            "transitions_per_s": len(transitions) / wall,
            "transitions_per_cpu_s": len(transitions) / max(cpu, 1e-9),
            "seconds": wall,
        }
    return out
