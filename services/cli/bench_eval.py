"""``a2pr bench eval``: evaluation speed, as JSON (figures only, never asserted in tests).

- raw MuJoCo: ``env.step`` with random actions in a tight loop (Hopper-v5), the ceiling;
- one actor in this process: rollout episodes/s and env steps/s through the shared rollout code
  (``a2pr_core.evaluation``, the code every actor runs), as a fraction of the raw MuJoCo rate on
  the very same episodes (seeds and actions replayed without the policy) and of the raw loop;
- Monte-Carlo true Q: seconds and env steps per start state;
- the Ray pool with 1 and with ``--actors`` actors: episodes/s and env steps/s per checkpoint
  (warm: checkpoint already loaded; and the first, cold one) and the speed-up;
- checkpoint-to-result latency through the real service: an in-process learner on 127.0.0.1
  trains a short run on a tiny dataset while the evaluator follows it.

Without ``--checkpoint`` the policy is an untrained A2PR agent (official architecture), whose
Hopper episodes end after ~35 steps: the figures then weigh resets and short episodes heavily.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from services.cli.options import add_episodes, add_evaluator_actors, add_json_out, train_setting_arguments


def add_eval_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``eval`` to ``a2pr bench``'s sub-commands (``services.cli.bench``)."""
    p = sub.add_parser(
        "eval",
        help="evaluation speed: raw MuJoCo, per actor, Ray pool, service latency",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--checkpoint", type=Path, default=None, help="checkpoint to roll out (default: an untrained A2PR agent)"
    )
    add_episodes(p, 64, per="measurement")
    train_setting_arguments(p, ["mc_states"], defaults={"mc_states": 32})  # enough states to time
    add_evaluator_actors(p, note="the pool of the multi-actor figure")
    p.add_argument("--raw-steps", type=int, default=20000, help="env steps of the raw MuJoCo measurement")
    p.add_argument(
        "--repeats", type=int, default=5, help="repeats; medians (raw MuJoCo: best) are reported (default: 5)"
    )
    p.add_argument("--no-ray", action="store_true", help="skip the Ray pool figures")
    p.add_argument("--no-service", action="store_true", help="skip the learner-to-evaluator latency")
    p.add_argument("--service-steps", type=int, default=600, help="training steps of the latency run (default: 600)")
    add_json_out(p)
    p.set_defaults(func=cmd_bench_eval)


def untrained_checkpoint(env_id: str = "Hopper-v5") -> bytes:
    from a2pr_core.algos import build_algorithm
    from a2pr_core.checkpoint import checkpoint_bytes
    from a2pr_core.config import TrainConfig
    from a2pr_core.data.dataset import ObservationNormalizer
    from a2pr_core.training import environment_info

    obs_dim, act_dim, max_action = environment_info(env_id)
    cfg = TrainConfig(algo="a2pr", task="hopper-medium-replay", steps=1000)
    algo = build_algorithm("a2pr", cfg.algo_config(), obs_dim, act_dim, max_action, "cpu", 0)
    return checkpoint_bytes(
        algo,
        step=1000,
        train_config=cfg,
        normalizer=ObservationNormalizer.identity(obs_dim),
        env_id=env_id,
        ref_min_score=-20.272305,
        ref_max_score=3234.3,
    )


def _clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def raw_env_rate(env_id: str, steps: int, repeats: int) -> dict[str, float]:
    """Env steps per wall and per CPU second of ``env.step`` with random actions (reset on
    episode end), best of ``repeats``."""
    from a2pr_core.envs.tasks import make_env

    env = make_env(env_id)
    rng = np.random.default_rng(0)
    shape = env.action_space.shape
    assert shape is not None  # a Box
    actions = rng.uniform(-1, 1, (steps, *shape)).astype(np.float32)
    wall = cpu = float("inf")
    for r in range(repeats):
        env.reset(seed=r)
        w0, c0 = _clock()
        for a in actions:
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                env.reset()
        w1, c1 = _clock()
        wall, cpu = min(wall, w1 - w0), min(cpu, c1 - c0)
    env.close()
    return {"per_wall_second": steps / wall, "per_cpu_second": steps / cpu}


def _record_actions(envs: list[Any], log: list[tuple[int | None, list[np.ndarray]]]) -> None:
    """Make ``envs`` append (reset seed, actions taken) of every episode to ``log``."""
    for env in envs:
        current: dict[str, Any] = {}

        def reset(*args: Any, _orig: Any = env.reset, _cur: dict[str, Any] = current, **kw: Any) -> Any:
            _cur["episode"] = (kw.get("seed"), [])
            log.append(_cur["episode"])
            return _orig(*args, **kw)

        def step(action: Any, _orig: Any = env.step, _cur: dict[str, Any] = current) -> Any:
            _cur["episode"][1].append(np.array(action))
            return _orig(action)

        env.reset, env.step = reset, step


def in_process(data: bytes, episodes: int, mc_states: int, repeats: int) -> dict[str, Any]:
    """One actor's rates: the plain worker in this process (one torch thread). Each repeat
    rolls the episodes out, then replays the very same episodes (reset seeds and the actions
    the policy took) on a bare environment with no policy: the ratio of the two is the share
    of the raw MuJoCo speed the actor keeps. Medians over repeats; wall clock and CPU time (the
    CPU figure is the one to trust on a machine shared with other jobs)."""
    from a2pr_core.envs.tasks import make_env
    from services.evaluator.actors import EvaluatorWorker, WorkItem

    worker = EvaluatorWorker(0)
    worker.run(WorkItem("bench", 0, "returns", tuple(range(16)), seed=0), data)  # load + warm up
    env_id = worker._checkpoint(("bench", 0), data)[0].env_id
    log: list[tuple[int | None, list[np.ndarray]]] = []
    _record_actions(worker._envs.get(env_id, worker.batch), log)
    env = make_env(env_id)
    rows: list[dict[str, float]] = []
    for _ in range(repeats):
        log.clear()
        w0, c0 = _clock()
        r = worker.run(WorkItem("bench", 0, "returns", tuple(range(episodes)), seed=0), data)
        w1, c1 = _clock()
        for seed, actions in log:
            env.reset(seed=seed)
            for a in actions:
                env.step(a)
        w2, c2 = _clock()
        rows.append({"steps": r.env_steps, "wall": w1 - w0, "cpu": c1 - c0, "env_wall": w2 - w1, "env_cpu": c2 - c1})
    env.close()
    mc = []
    for _ in range(repeats):
        m = worker.run(WorkItem("bench", 0, "value", tuple(range(mc_states)), seed=0), data)
        mc.append((m.seconds, m.cpu_seconds, m.env_steps))
    worker.close()

    def med(key: str) -> float:
        return float(np.median([row[key] for row in rows]))

    steps = rows[0]["steps"]
    return {
        "episodes": episodes,
        "mean_episode_length": steps / episodes,
        "episodes_per_s": episodes / med("wall"),
        "env_steps_per_s": steps / med("wall"),
        "env_steps_per_cpu_s": steps / med("cpu"),
        "same_episodes_env_only_steps_per_s": steps / med("env_wall"),
        "same_episodes_env_only_steps_per_cpu_s": steps / med("env_cpu"),
        "fraction_of_raw_wall": float(np.median([row["env_wall"] / row["wall"] for row in rows])),
        "fraction_of_raw_cpu": float(np.median([row["env_cpu"] / row["cpu"] for row in rows])),
        "mc_seconds_per_state": float(np.median([w for w, _, _ in mc])) / mc_states,
        "mc_cpu_seconds_per_state": float(np.median([c for _, c, _ in mc])) / mc_states,
        "mc_env_steps_per_state": mc[0][2] / mc_states,
    }


def pool_rates(data: bytes, actors: int, episodes: int, mc_states: int, repeats: int) -> dict[str, Any]:
    from services.evaluator.pool import EvalPlan, EvaluatorPool

    pool = EvaluatorPool(actors)
    try:
        t0 = time.perf_counter()
        pool.wait_ready()
        startup = time.perf_counter() - t0
        plan = EvalPlan(episodes=episodes, mc_states=0, seed=0)
        cold = pool.evaluate("bench", data, plan, step=0)
        runs = [pool.evaluate("bench", data, plan, step=0) for _ in range(repeats)]
        warm = sorted(runs, key=lambda o: o.seconds)[len(runs) // 2]  # the median run
        full = pool.evaluate("bench", data, EvalPlan(episodes=10, mc_states=10, noise_sigmas=(1.0,), seed=0), step=1)
        return {
            "actors": actors,
            "startup_seconds": startup,
            "cold_checkpoint_seconds": cold.seconds,
            "episodes_per_s": warm.episodes / warm.seconds,
            "env_steps_per_s": warm.env_steps / warm.seconds,
            "env_steps_per_s_per_actor": warm.env_steps / warm.seconds / actors,
            "env_steps_per_actor_cpu_s": warm.env_steps / warm.actor_cpu_seconds if warm.actor_cpu_seconds else None,
            # CPU the actors got, as a share of one core each for the whole evaluation: below
            # 1 means other processes took the cores (the speed-up cannot exceed actors x this).
            "actor_cpu_share": warm.actor_cpu_seconds / (actors * warm.seconds),
            "protocol_checkpoint_seconds": full.seconds,
            "protocol_checkpoint": "10 episodes + 10 Monte-Carlo states + 10 noisy episodes (sigma 1), new checkpoint",
        }
    finally:
        pool.close()


def service_latency(actors: int, steps: int) -> dict[str, Any]:
    """A short run on an in-process learner followed by the evaluator: seconds from each
    checkpoint being written to its results being reported."""
    import h5py

    from a2pr_core.data.factory.smoke import random_hopper_arrays
    from services.evaluator.driver import run_evaluator
    from services.evaluator.pool import EvaluatorPool
    from services.learner.client import LearnerClient
    from services.learner.server import serve

    with tempfile.TemporaryDirectory(prefix="a2pr-bench-") as tmp:
        data_dir = Path(tmp) / "data"
        data_dir.mkdir()
        with h5py.File(data_dir / "tiny-hopper.hdf5", "w") as f:
            for k, v in random_hopper_arrays(600, 0, horizon=50).items():
                f[k] = v
        server = serve(port=0, root_dir=Path(tmp) / "root", metrics_port=None, data_dir=data_dir, mcap=False)
        pool = EvaluatorPool(actors)
        pool.wait_ready()
        stop = threading.Event()
        ready: list[Any] = []
        thread = threading.Thread(
            target=run_evaluator,
            args=(server.address,),
            kwargs={"pool": pool, "stop_event": stop, "on_ready": ready.append},
            daemon=True,
        )
        thread.start()
        client = LearnerClient(server.address)
        try:
            while not ready:
                time.sleep(0.05)
            driver = ready[0]
            every = max(steps // 4, 1)
            t0 = time.perf_counter()
            run = client.start(
                "a2pr",
                "hopper-random",
                steps,
                dataset="tiny-hopper.hdf5",
                overrides={"batch_size": 32},
                checkpoint_every=every,
                eval_every=every,
                eval_episodes=10,
                mc_states=10,
                noise_sigmas=(1.0,),
            )
            deadline = time.monotonic() + 600
            while time.monotonic() < deadline:
                time.sleep(0.1)
                if client.get(run.run_id).state.ended and run.run_id in driver.follows and driver.idle():
                    break
            follow = driver.follows[run.run_id]
            lat = [x[3] for x in follow.latencies]
            by_step: dict[int, float] = {}
            for step, _, _, seconds in follow.latencies:
                by_step[step] = max(by_step.get(step, 0.0), seconds)
            return {
                "actors": actors,
                "training_steps": steps,
                "checkpoints_evaluated": sorted(follow.evaluated),
                "checkpoints_skipped": sorted(follow.skipped_all),
                "latency_seconds_per_checkpoint": {str(k): v for k, v in sorted(by_step.items())},
                "latency_seconds_median": float(np.median(lat)) if lat else None,
                "latency_seconds_max": max(lat) if lat else None,
                "run_seconds": time.perf_counter() - t0,
                "note": "the learner trains on the same CPUs while the evaluator works",
            }
        finally:
            stop.set()
            thread.join(timeout=60)
            client.close()
            pool.close()
            server.stop()


def cmd_bench_eval(args: argparse.Namespace) -> int:
    from a2pr_core.checkpoint import CheckpointError, read_checkpoint_meta
    from a2pr_core.threads import configure_threads

    configure_threads(1)
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    try:
        data = args.checkpoint.read_bytes() if args.checkpoint else untrained_checkpoint()
        meta = read_checkpoint_meta(data)
    except (OSError, CheckpointError) as exc:
        print(f"a2pr bench eval: {exc}", file=sys.stderr)
        return 2
    env_id = str(meta["env_id"])
    out: dict[str, Any] = {
        "env_id": env_id,
        "policy": str(args.checkpoint) if args.checkpoint else "untrained a2pr (official architecture)",
        "cpus": os.cpu_count(),
        "torch_threads": 1,
    }
    raw = raw_env_rate(env_id, args.raw_steps, args.repeats)
    out["raw_env_steps"] = raw
    one = in_process(data, args.episodes, args.mc_states, args.repeats)
    one["fraction_of_raw_continuous_cpu"] = one["env_steps_per_cpu_s"] / raw["per_cpu_second"]
    out["actor_in_process"] = one
    print(json.dumps({"progress": "in-process figures done"}), file=sys.stderr, flush=True)
    if not args.no_ray:
        import ray

        from services.evaluator.pool import init_ray

        init_ray(
            num_cpus=max(2, args.actors), temp_dir=str(Path(tempfile.gettempdir()) / f"a2pr-ray-bench-{os.getpid()}")
        )
        try:
            pools = [pool_rates(data, n, args.episodes, args.mc_states, args.repeats) for n in sorted({1, args.actors})]
            out["pool"] = pools
            if len(pools) == 2:
                out["pool_speedup"] = pools[1]["episodes_per_s"] / pools[0]["episodes_per_s"]
                out["pool_speedup_per_actor_cpu"] = (
                    pools[1]["env_steps_per_actor_cpu_s"] * args.actors / pools[0]["env_steps_per_actor_cpu_s"]
                    if pools[0]["env_steps_per_actor_cpu_s"] and pools[1]["env_steps_per_actor_cpu_s"]
                    else None
                )
            out["load_average"] = os.getloadavg()
            if not args.no_service:
                out["service"] = [service_latency(n, args.service_steps) for n in sorted({1, args.actors})]
        finally:
            ray.shutdown()
    text = json.dumps(out, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0
