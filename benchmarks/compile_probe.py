"""Would ``torch.compile`` close the learner's gap? A probe, not a product path.

Measures, in one process with the same threads (figures, not assertions; JSON on stdout):

- ``td3bc.eager``: TD3+BC's own ``update`` (the product path).
- ``td3bc.compiled_losses``: the same step with the critic and actor *loss* computations
  compiled (inductor fuses the elementwise work of forward and backward); ``autograd.grad`` and
  the fused Adam stay eager.
- ``td3bc.compiled_step``: the whole critic step and actor step (loss, gradient through
  ``torch.func.grad_and_value``, Adam written out, target update) each one compiled graph, and
  ``td3bc.functional_eager``, the same functions uncompiled.
- ``a2pr.eager`` and ``a2pr.compiled_modules``: A2PR (official architecture) with every
  network's forward compiled (``nn.Module.compile``).

::

    python benchmarks/compile_probe.py --seconds 5
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from typing import Any

import torch
from torch.func import functional_call, grad_and_value

from a2pr_core import losses
from a2pr_core.algos import build_algorithm
from a2pr_core.bench import learner as bench
from a2pr_core.config import resolve_algo_config
from a2pr_core.threads import configure_threads
from a2pr_core.torchutil import optimizer_step

CPU = torch.device("cpu")
BATCH = 256


def _rate(step: Callable[[], Any], seconds: float) -> dict[str, float]:
    w0, c0 = time.perf_counter(), time.process_time()
    for _ in range(6):  # warm-up, compilation included
        step()
    warm = {"warmup_wall_s": time.perf_counter() - w0, "warmup_cpu_s": time.process_time() - c0}
    t = bench.time_loop(step, CPU, seconds, warmup=4)
    return {"steps_per_cpu_s": t.per_cpu_s, "steps_per_s": t.per_wall_s, **warm}


def _td3bc(buf: bench.TransitionBuffer, mode: str, seconds: float) -> dict[str, float]:
    cfg = resolve_algo_config("td3bc", "hopper-medium", {"batch_size": BATCH})
    alg = build_algorithm("td3bc", cfg, bench.OBS_DIM, bench.ACT_DIM, bench.MAX_ACTION, CPU, 0)
    if mode == "eager":
        return _rate(lambda: alg.update(buf.sample(BATCH, alg.generator)), seconds)
    nets = alg.networks
    critic, actor = nets["critic"], nets["actor"]

    def targets(s2: torch.Tensor, r: torch.Tensor, d: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            na = losses.smoothed_target_action(nets["actor_target"](s2), noise, cfg.noise_clip, bench.MAX_ACTION)
            tq1, tq2 = nets["critic_target"](s2, na)
            return losses.td_target(r, d, cfg.gamma, torch.minimum(tq1, tq2))

    def actor_objective(pi: torch.Tensor, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        q_pi = critic.q1_value(s, pi)
        loss, _ = losses.regularized_actor_loss(losses.q_normalizer(cfg.alpha, q_pi), q_pi, pi, a, 1.0)
        return loss

    it = [0]
    if mode == "compiled_losses":

        def critic_loss(s, a, r, d, s2, noise):
            q1, q2 = critic(s, a)
            return losses.twin_critic_loss(q1, q2, targets(s2, r, d, noise))

        def actor_loss(s, a):
            return actor_objective(actor(s), s, a)

        critic_loss_c = torch.compile(critic_loss, dynamic=False)
        actor_loss_c = torch.compile(actor_loss, dynamic=False)

        def step() -> None:
            b = buf.sample(BATCH, alg.generator)
            it[0] += 1
            noise = alg.randn(b.actions.shape) * cfg.policy_noise
            loss = critic_loss_c(b.observations, b.actions, b.rewards, b.dones, b.next_observations, noise)
            optimizer_step(alg.optimizers["critic"], alg.params("critic"), loss)
            if it[0] % cfg.policy_freq == 0:
                optimizer_step(alg.optimizers["actor"], alg.params("actor"), actor_loss_c(b.observations, b.actions))
                alg.soft_update_targets()

        return _rate(step, seconds)

    # Functional steps: parameters in, gradient by torch.func, Adam written out, in place.
    cnames, cparams = zip(*critic.named_parameters())
    anames, aparams = zip(*actor.named_parameters())
    moments = {
        k: ([torch.zeros_like(p) for p in ps], [torch.zeros_like(p) for p in ps], torch.zeros(()))
        for k, ps in (("critic", cparams), ("actor", aparams))
    }
    lr, (b1, b2), eps = cfg.critic_lr, (0.9, 0.999), 1e-8

    def adam_(params, grads, key: str) -> None:
        ms, vs, t = moments[key]
        t.add_(1)
        c1, c2 = 1 - b1**t, 1 - b2**t
        for p, g, m, v in zip(params, grads, ms, vs):
            m.lerp_(g, 1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            p.sub_(lr * (m / c1) / ((v / c2).sqrt_().add_(eps)))

    def critic_loss_f(params, s, a, y):
        q1, q2 = functional_call(critic, dict(zip(cnames, params)), (s, a))
        return losses.twin_critic_loss(q1, q2, y)

    def actor_loss_f(params, s, a):
        return actor_objective(functional_call(actor, dict(zip(anames, params)), (s,)), s, a)

    def critic_step(s, a, r, d, s2, noise):
        grads, loss = grad_and_value(critic_loss_f)(list(cparams), s, a, targets(s2, r, d, noise))
        with torch.no_grad():
            adam_(cparams, grads, "critic")
        return loss.detach()

    def actor_step(s, a):
        grads, loss = grad_and_value(actor_loss_f)(list(aparams), s, a)
        with torch.no_grad():
            adam_(aparams, grads, "actor")
            for tgt, src in (("critic_target", cparams), ("actor_target", aparams)):
                tp = list(nets[tgt].parameters())
                torch._foreach_mul_(tp, 1 - cfg.tau)
                torch._foreach_add_(tp, list(src), alpha=cfg.tau)
        return loss.detach()

    if mode == "compiled_step":
        critic_step = torch.compile(critic_step, dynamic=False)
        actor_step = torch.compile(actor_step, dynamic=False)

    def fstep() -> None:
        b = buf.sample(BATCH, alg.generator)
        it[0] += 1
        noise = alg.randn(b.actions.shape) * cfg.policy_noise
        critic_step(b.observations, b.actions, b.rewards, b.dones, b.next_observations, noise)
        if it[0] % cfg.policy_freq == 0:
            actor_step(b.observations, b.actions)

    return _rate(fstep, seconds)


def _a2pr(buf: bench.TransitionBuffer, mode: str, seconds: float) -> dict[str, float]:
    cfg = resolve_algo_config("a2pr", "hopper-medium", {"batch_size": BATCH})
    alg = build_algorithm("a2pr", cfg, bench.OBS_DIM, bench.ACT_DIM, bench.MAX_ACTION, CPU, 0)
    if mode == "compiled_modules":
        for module in alg.networks.values():
            module.compile(dynamic=False)
    return _rate(lambda: alg.update(buf.sample(BATCH, alg.generator)), seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="measuring time per figure")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = parser.parse_args()
    configure_threads(args.threads)
    buf = bench.make_buffer(bench.synthetic_dataset(100_000), CPU)
    out: dict[str, Any] = {"threads": args.threads, "torch": torch.__version__, "td3bc": {}, "a2pr": {}}
    for mode in ("eager", "compiled_losses", "functional_eager", "compiled_step"):
        out["td3bc"][mode] = _td3bc(buf, mode, args.seconds)
    for mode in ("eager", "compiled_modules"):
        out["a2pr"][mode] = _a2pr(buf, mode, args.seconds)
    for algo, base in (("td3bc", "eager"), ("a2pr", "eager")):
        ref = out[algo][base]["steps_per_cpu_s"]
        out[algo]["speedup_per_cpu_s_vs_eager"] = {
            m: r["steps_per_cpu_s"] / ref
            for m, r in out[algo].items()
            if isinstance(r, dict) and "steps_per_cpu_s" in r
        }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
