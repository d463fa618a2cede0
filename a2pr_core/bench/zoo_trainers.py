"""Speed of the zoo's candidate trainers on one environment, measured side by side in one process.

Each trainer runs SAC with the same hyperparameters (SB3's defaults, 256-256 networks, batch
256, one gradient step per env step): ``learning_starts`` uniform-random steps, then ``prime``
learning steps that are not timed (JAX compiles its update there), then ``steps`` timed learning
steps. The figure is env steps per CPU second of this process (``time.process_time``, every
thread counted), which a shared host moves less than wall time; wall-clock steps/s is reported
beside it. ``rounds`` repeats the trainers in turn, so a change of load on the host shows as a
spread rather than as a difference between trainers.

- ``lean``: ``lean_sac.LeanSAC`` (one torch thread);
- ``sb3``: stable-baselines3's SAC (one torch thread), the first zoo's trainer;
- ``sbx``: SBX's SAC (stable-baselines3 on JAX/Flax), if ``sbx-rl`` is installed (``pip install
  -e .[sbx]``); XLA is asked for one intra-op thread.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable

from a2pr_core.envs.tasks import ENVIRONMENTS, make_env

BENCH_TRAINERS = ("lean", "sb3", "sbx")


def _lean(env_id: str, learning_starts: int) -> tuple[Callable[[int], None], str]:
    from a2pr_core.data.factory.lean_sac import LeanSAC, LeanSACConfig

    run = LeanSAC(env_id, LeanSACConfig(learning_starts=learning_starts), seed=0)
    return (lambda n: run.run(run.step + n)), "a2pr lean_sac"


def _sb3_like(module: str, env_id: str, learning_starts: int, total: int) -> tuple[Callable[[int], None], str]:
    import importlib

    lib = importlib.import_module(module)
    kwargs = {"device": "cpu"} if module == "stable_baselines3" else {}
    model = lib.SAC(
        "MlpPolicy",
        make_env(env_id),
        learning_starts=learning_starts,
        buffer_size=total + 1,
        seed=0,
        verbose=0,
        **kwargs,
    )
    state = {"first": True}

    def step(n: int) -> None:
        model.learn(total_timesteps=n, reset_num_timesteps=state["first"])
        state["first"] = False

    return step, f"{module} {lib.__version__}"


def bench_zoo(
    env: str = "hopper",
    *,
    steps: int = 2_000,
    learning_starts: int = 1_000,
    prime: int = 200,
    rounds: int = 1,
    trainers: tuple[str, ...] = BENCH_TRAINERS,
) -> dict:
    """Env steps per CPU second of each trainer in ``trainers``; see the module docstring."""
    import torch

    if env not in ENVIRONMENTS:
        raise ValueError(f"env: unknown environment {env!r}; expected one of {sorted(ENVIRONMENTS)}")
    unknown = [t for t in trainers if t not in BENCH_TRAINERS]
    if unknown:
        raise ValueError(f"trainers: unknown {unknown}; expected some of {list(BENCH_TRAINERS)}")
    if steps <= 0 or learning_starts < 0 or prime < 0 or rounds <= 0:
        raise ValueError(
            f"steps/learning_starts/prime/rounds: expected > 0 / >= 0 / >= 0 / > 0, got "
            f"{steps}/{learning_starts}/{prime}/{rounds}"
        )
    torch.set_num_threads(1)
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
    env_id = ENVIRONMENTS[env].env_id
    total = learning_starts + prime + steps
    results: dict[str, dict] = {}
    load_before = os.getloadavg()
    for _ in range(rounds):
        for name in trainers:
            entry = results.setdefault(name, {"env_steps_per_cpu_second": [], "env_steps_per_second": []})
            if "error" in entry:
                continue
            try:
                if name == "lean":
                    step, version = _lean(env_id, learning_starts)
                else:
                    step, version = _sb3_like(
                        "stable_baselines3" if name == "sb3" else "sbx", env_id, learning_starts, total
                    )
            except ImportError as exc:
                results[name] = {"error": f"not installed ({exc}); pip install -e '.[sbx]'"}
                continue
            entry["version"] = version
            step(learning_starts + prime)
            c0, w0 = time.process_time(), time.perf_counter()
            step(steps)
            cpu, wall = time.process_time() - c0, time.perf_counter() - w0
            entry["env_steps_per_cpu_second"].append(round(steps / cpu, 1))
            entry["env_steps_per_second"].append(round(steps / wall, 1))
    for entry in results.values():
        if "error" not in entry:
            entry["median_env_steps_per_cpu_second"] = statistics.median(entry["env_steps_per_cpu_second"])
    summary = {name: e["median_env_steps_per_cpu_second"] for name, e in results.items() if "error" not in e}
    out = {
        "benchmark": "zoo trainers: SAC env steps per CPU second, learning phase",
        "env_id": env_id,
        "steps": steps,
        "learning_starts": learning_starts,
        "prime": prime,
        "rounds": rounds,
        "torch_threads": torch.get_num_threads(),
        "load_average_before": [round(x, 2) for x in load_before],
        "load_average_after": [round(x, 2) for x in os.getloadavg()],
        "trainers": results,
    }
    if "sb3" in summary:
        out["speedup_vs_sb3"] = {k: round(v / summary["sb3"], 2) for k, v in summary.items()}
    return out
