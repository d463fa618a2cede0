"""``a2pr bench soak``: one learner through hundreds of short runs, with faults, as JSON.

A learner (``a2pr learner serve`` in a subprocess on 127.0.0.1, each run in a process of its
own) and an evaluator (``run_evaluator`` on a local Ray, in this process) go through ``--runs``
short runs of mixed algorithms (td3bc, iql, a2pr; a few dozen steps on a 600-transition Hopper
dataset, a checkpoint and an evaluation every ``--checkpoint-every`` steps), ``--concurrency``
of them at once, while reader threads call ``WatchRun``, ``ListRuns`` and ``ListEvaluations``.
Some runs are stopped (``StopTraining``) a moment after they start; at ``--kill-learner-at``
of the runs the learner is SIGKILLed and restarted on the same root and port (its runs resume);
at ``--kill-actor-at`` an evaluator actor is killed (``ray.kill``). Before the runs, 200 idle TCP
connections (half send only the HTTP/2 preface) test the learner's connection limits.

Every ``--sample-every`` ended runs it records the learner's RSS, open file descriptors,
threads and child processes (``/proc``), the size and series count of its ``/metrics``, the
registry's size on disk and the p50/p99 latency of ``ListRuns`` (one page of 100, a dashboard's
call) since the last sample. At the end it checks:

- every run ended COMPLETED or STOPPED (a run the kill interrupted was resumed);
- no evaluation lost or duplicated: every scheduled checkpoint on disk (its step a multiple of
  ``eval_every``, or the run's last) has a result of each kind of the run's plan or is recorded
  skipped, and no (step, kind) is listed twice;
- no run's reported step ever went down, as seen by each reader (``ListRuns`` polls, each
  ``WatchRun`` stream's snapshots and progress events), across the restart;
- growth per 100 runs, fitted over the samples after the restart, within ``GROWTH_BOUNDS``;
- no call failed but while the learner was down (UNAVAILABLE then).

Exit status 0 when every invariant holds. ``--out`` writes the JSON, ``--plot`` a PNG of the curves.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import random
import signal
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from services.cli.soak_checks import GROWTH_BOUNDS, check_invariants, growth_invariants, plot_soak
from services.cli.soak_learner import Readers, SoakLearner, make_dataset, open_idle_connections, sample

ALGOS = ("td3bc", "iql", "a2pr")
TASK = "hopper-random"
DATASET = "soak-hopper.hdf5"
#: After the learner is back, clients' channels reconnect on gRPC's backoff (1 s, 1.6 s, ...):
#: failed calls this long after the restart count as the restart's.
RESTART_GRACE_S = 15.0


@dataclasses.dataclass
class SoakConfig:
    """One soak's settings (the command's flags)."""

    runs: int = 200
    concurrency: int = 3
    steps: int = 40
    checkpoint_every: int = 20
    transitions: int = 600
    actors: int = 1
    stop_fraction: float = 0.1
    kill_learner_at: float = 0.15
    kill_actor_at: float = 0.5
    sample_every: int = 50
    idle_connections: int = 200
    time_limit_s: float = 1200.0
    settle_s: float = 180.0
    seed: int = 0
    run_threads: bool = False
    root: Path | None = None


def add_soak_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``soak`` to ``a2pr bench``'s sub-commands (``services.cli.bench``)."""
    p = sub.add_parser(
        "soak",
        help="one learner through hundreds of short runs, readers and faults; growth and invariants",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    d = SoakConfig()
    p.add_argument("--run-count", dest="runs", type=int, default=d.runs, help=f"runs to go through (default: {d.runs})")
    p.add_argument("--concurrency", type=int, default=d.concurrency, help=f"runs at once (default: {d.concurrency})")
    p.add_argument("--steps", type=int, default=d.steps, help=f"training steps per run (default: {d.steps})")
    p.add_argument(
        "--checkpoint-every", type=int, default=d.checkpoint_every, help="checkpoint and evaluation interval"
    )
    p.add_argument("--actors", type=int, default=d.actors, help=f"evaluator Ray actors (default: {d.actors})")
    p.add_argument("--stop-fraction", type=float, default=d.stop_fraction, help="share of runs stopped early")
    p.add_argument(
        "--kill-learner-at",
        type=float,
        default=d.kill_learner_at,
        help="SIGKILL the learner after this share of the runs started (default: %(default)g; 0: never)",
    )
    p.add_argument(
        "--kill-actor-at",
        type=float,
        default=d.kill_actor_at,
        help="kill an evaluator actor after this share (default: %(default)g; 0: never)",
    )
    p.add_argument(
        "--sample-every", type=int, default=d.sample_every, help="ended runs between samples (default: %(default)d)"
    )
    p.add_argument(
        "--idle-connections", type=int, default=d.idle_connections, help="idle TCP connections opened first (0: none)"
    )
    p.add_argument(
        "--time-limit",
        type=float,
        default=d.time_limit_s,
        help="stop starting runs after this many seconds (default: %(default)g)",
    )
    p.add_argument("--seed", type=int, default=d.seed, help="seed of the random choices (default: 0)")
    p.add_argument(
        "--run-threads",
        action="store_true",
        help="the learner trains runs in its threads (a2pr learner serve --run-threads): no process start-up "
        "per run, so many more runs per minute on a small machine; its RSS then includes training",
    )
    p.add_argument(
        "--root", type=Path, default=None, help="keep the learner's root here (default: a temporary directory)"
    )
    p.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    p.add_argument("--plot", type=Path, default=None, help="write a PNG of the curves here")
    p.set_defaults(func=cmd_soak)


def cmd_soak(args: argparse.Namespace) -> int:
    cfg = SoakConfig(
        runs=args.runs,
        concurrency=args.concurrency,
        steps=args.steps,
        checkpoint_every=args.checkpoint_every,
        actors=args.actors,
        stop_fraction=args.stop_fraction,
        kill_learner_at=args.kill_learner_at,
        kill_actor_at=args.kill_actor_at,
        sample_every=args.sample_every,
        idle_connections=args.idle_connections,
        time_limit_s=args.time_limit,
        seed=args.seed,
        run_threads=args.run_threads,
        root=args.root,
    )
    result = run_soak(cfg, log=lambda m: print(f"... {m}", file=sys.stderr, flush=True))
    if sys.argv[1:3] == ["bench", "soak"]:
        result["command"] = "a2pr bench soak " + " ".join(sys.argv[3:])
    text = json.dumps(result, indent=2)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
    if args.plot is not None:
        plot_soak(result, args.plot)
    return 0 if result["ok"] else 1


# -------------------------------------------------------------------------------------- soak


def run_soak(cfg: SoakConfig, log: Callable[[str], None] = lambda m: None) -> dict[str, Any]:
    """Run one soak (see the module's docstring); returns the JSON-able result."""
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # local Ray on 127.0.0.1
    import torch

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="a2pr-soak-") as tmp:
        base = Path(tmp)
        root = cfg.root or base / "root"
        data = base / "data"
        data.mkdir()
        make_dataset(data / DATASET, cfg.transitions)
        learner = SoakLearner(root, data, base / "learner.log", cfg.run_threads)
        learner.start()
        try:
            return _soak(cfg, learner, base, log)
        finally:
            learner.stop()


def _soak(cfg: SoakConfig, learner: SoakLearner, base: Path, log: Callable[[str], None]) -> dict[str, Any]:
    import ray

    from services.evaluator.driver import EvaluatorDriver, run_evaluator
    from services.learner.client import LearnerClient
    from services.records import RunState

    rng = random.Random(cfg.seed)
    started = time.monotonic()
    idle = None
    if cfg.idle_connections:
        idle = open_idle_connections(learner, cfg.idle_connections, wait_s=30.0)
        log(f"idle connections: {idle}")

    stop_evaluator = threading.Event()
    drivers: list[EvaluatorDriver] = []
    evaluator = threading.Thread(
        target=run_evaluator,
        kwargs=dict(
            learner_address=learner.address,
            num_actors=cfg.actors,
            stop_event=stop_evaluator,
            max_steps=50,
            on_ready=drivers.append,
            ray_temp_dir=str(base / "ray"),
        ),
        name="soak-evaluator",
        daemon=True,
    )
    evaluator.start()
    deadline = time.monotonic() + 300
    while not drivers and time.monotonic() < deadline and evaluator.is_alive():
        time.sleep(0.5)
    if not drivers:
        raise RuntimeError("the evaluator did not start")
    readers = Readers(learner.address, cfg.seed)
    readers.start()
    faults: list[dict[str, Any]] = []
    samples: list[dict[str, Any]] = []
    run_ids: list[str] = []
    stopped: set[str] = set()
    errors: Counter[str] = Counter()
    client = LearnerClient(learner.address, timeout=30)
    restart_at = len(samples)
    kill_learner_at = int(cfg.runs * cfg.kill_learner_at) if cfg.kill_learner_at > 0 else -1
    kill_actor_at = int(cfg.runs * cfg.kill_actor_at) if cfg.kill_actor_at > 0 else -1
    list_mark = 0
    timed_out = False

    done_states = (RunState.COMPLETED, RunState.STOPPED, RunState.FAILED)
    waiting = [RunState.PENDING, RunState.RUNNING, RunState.STOPPING, RunState.INTERRUPTED]

    def ended_count() -> int:
        return sum(1 for r in client.list(page_size=1000) if r.state in done_states)

    try:
        next_sample = 0
        while True:
            try:  # only the runs not ended: the driver's own calls stay as cheap as the readers'
                listed = client.list(waiting, page_size=100)
            except Exception as exc:  # counted; the loop goes on
                readers.error("driver.ListRuns", exc)
                time.sleep(1)
                continue
            active = [r for r in listed if r.state is not RunState.INTERRUPTED]
            ended = len(run_ids) - len(listed)
            if ended >= next_sample:
                with readers.lock:
                    lat = [s for t, s in readers.list_latency[list_mark:]]
                    list_mark = len(readers.list_latency)
                samples.append(sample(learner, ended, started, lat))
                log(f"sample: {samples[-1]}")
                next_sample = ended + cfg.sample_every if ended < cfg.runs else cfg.runs + 10**9
            if len(run_ids) >= cfg.runs or timed_out:
                if not active:
                    break
            elif time.monotonic() - started > cfg.time_limit_s:
                timed_out = True
                log(f"time limit: {len(run_ids)} runs started")
            elif len(active) < cfg.concurrency:
                algo = ALGOS[len(run_ids) % len(ALGOS)]
                run = client.start(
                    algo, TASK, cfg.steps, dataset=DATASET, overrides={"batch_size": 32}, seed=len(run_ids),
                    checkpoint_every=cfg.checkpoint_every, eval_every=cfg.checkpoint_every, log_every=10,
                    eval_episodes=1, mc_states=1,
                )  # fmt: skip
                run_ids.append(run.run_id)
                with readers.lock:
                    readers.run_ids.append(run.run_id)
                if rng.random() < cfg.stop_fraction:
                    stopped.add(run.run_id)
                    timer = threading.Timer(rng.uniform(1.0, 6.0), _stop_quietly, args=(client, run.run_id, readers))
                    timer.daemon = True
                    timer.start()
                if len(run_ids) == kill_learner_at:
                    time.sleep(rng.uniform(2.0, 5.0))  # let it train past a checkpoint
                    faults.append(_kill_and_restart(learner, readers, log))
                    restart_at = len(samples)
                if len(run_ids) == kill_actor_at:
                    faults.append(_kill_actor(drivers[0], ray, log))
                continue
            time.sleep(0.3)
        # The evaluator's last reports: every followed stream done, nothing unreported.
        settle_deadline = time.monotonic() + cfg.settle_s
        while not drivers[0].idle() and time.monotonic() < settle_deadline:
            time.sleep(1)
        with readers.lock:
            lat = [s for t, s in readers.list_latency[list_mark:]]
        samples.append(sample(learner, ended_count(), started, lat))
        log(f"sample: {samples[-1]}")
    finally:
        readers.close()
        stop_evaluator.set()
        evaluator.join(60)
    invariants = check_invariants(client, learner.root, run_ids, stopped, readers, cfg.checkpoint_every, errors)
    client.close()
    invariants.update(growth_invariants(samples[restart_at:]))
    pct = lambda v: {  # noqa: E731
        "count": len(v),
        **({f"p{q}_ms": round(float(np.percentile(np.asarray(v) * 1e3, q)), 2) for q in (50, 99)} if v else {}),
    }
    return {
        "benchmark": "soak",
        "ok": all(i["ok"] for i in invariants.values()),
        "setup": {
            **{k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(cfg).items()},
            "algorithms": list(ALGOS),
            "task": TASK,
            "learner": "a2pr learner serve --max-runs 4"
            + (
                " --run-threads (runs in the learner's threads)"
                if cfg.run_threads
                else " (each run in its own process)"
            ),
            "cpus": os.cpu_count(),
            "date": time.strftime("%Y-%m-%d"),
        },
        "runs_started": len(run_ids),
        "runs_stopped_early": len(stopped),
        "timed_out": timed_out,
        "wall_s": round(time.monotonic() - started, 1),
        "idle_connections": idle,
        "faults": faults,
        "samples": samples,
        "samples_after_restart_from": restart_at,
        "growth_bounds_per_100_runs": {k: {"bound": b, "why": why} for k, (b, why) in GROWTH_BOUNDS.items()},
        "latency": {
            "ListRuns_page_of_100": pct([s for _, s in readers.list_latency]),
            "ListEvaluations": pct(readers.evals_latency),
            "WatchRun_first_event": pct(readers.watch_latency),
        },
        "errors": dict(readers.errors + errors),
        "errors_while_the_learner_was_down": dict(readers.down_errors),
        "invariants": invariants,
    }


def _stop_quietly(client: Any, run_id: str, readers: Readers) -> None:
    try:
        client.stop(run_id)
    except Exception as exc:  # the learner may be restarting: counted
        readers.error("StopTraining", exc)


def _kill_and_restart(learner: SoakLearner, readers: Readers, log: Callable[[str], None]) -> dict[str, Any]:
    readers.learner_down.set()
    t0 = time.monotonic()
    pid = learner.pid
    learner.kill(signal.SIGKILL)
    learner.start()
    down = time.monotonic() - t0
    readers.down_until = time.monotonic() + RESTART_GRACE_S
    readers.learner_down.clear()
    log(f"learner {pid} SIGKILLed and restarted as {learner.pid} in {down:.1f} s")
    return {"fault": "learner SIGKILL and restart", "old_pid": pid, "new_pid": learner.pid, "down_s": round(down, 1)}


def _kill_actor(driver: Any, ray: Any, log: Callable[[str], None]) -> dict[str, Any]:
    victim = driver.pool.actors[0]
    ray.kill(victim)
    log("evaluator actor 0 killed")
    return {"fault": "evaluator actor killed (ray.kill)", "actor": 0}
