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
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ALGOS = ("td3bc", "iql", "a2pr")
TASK = "hopper-random"
DATASET = "soak-hopper.hdf5"
PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"
#: After the learner is back, clients' channels reconnect on gRPC's backoff (1 s, 1.6 s, ...):
#: failed calls this long after the restart count as the restart's.
RESTART_GRACE_S = 15.0

#: Allowed growth per 100 runs (after the restart), and why:
GROWTH_BOUNDS: dict[str, tuple[float, str]] = {
    "rss_mb": (
        32.0,
        "nothing of a finished run stays in memory past its telemetry (20 runs kept); this leaves "
        "room for allocator and SQLite page-cache noise, not for a leak of ~0.3 MB per run",
    ),
    "fds": (
        8.0,
        "a finished run holds no file once its telemetry closes: open files are bounded by the active "
        "runs plus the 20 kept",
    ),
    "threads": (8.0, "as for files: an MCAP flush thread per open segment, bounded the same way"),
    "series": (60.0, "Prometheus series of ended runs are retired beyond the 20 newest: bounded, not per run"),
    "metrics_kb": (8.0, "follows the series"),
    "registry_kb": (
        1024.0,
        "the registry keeps every run's row and results by design (~1-3 KB a run): "
        "growth is expected, but linear and small",
    ),
}
#: Runs after the restart before growth is fitted: the learner keeps the telemetry of its 20
#: newest ended runs open, plus the active ones; until then the figures fill up by design.
WARM_UP_RUNS = 30
#: ListRuns (one page of 100) may get slower while the page fills; after that, its p50 at the
#: last sample is at most this factor of its p50 at the first sample with a full page, plus 10 ms.
LATENCY_FACTOR = 2.0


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


# ---------------------------------------------------------------------------------- processes


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _proc_status(pid: int) -> dict[str, int]:
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "Threads"):
            out[key] = int(value.split()[0])
    return out


def _children(pid: int) -> int:
    try:
        return len(Path(f"/proc/{pid}/task/{pid}/children").read_text().split())
    except OSError:
        return 0


class _Learner:
    """``a2pr learner serve`` on fixed ports, restartable on the same root."""

    def __init__(self, root: Path, data_dir: Path, log_path: Path, run_threads: bool = False) -> None:
        self.root, self.data_dir, self.log_path = root, data_dir, log_path
        self.run_threads = run_threads
        self.port, self.metrics_port = _free_port(), _free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.metrics_url = f"http://127.0.0.1:{self.metrics_port}/metrics"
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self, timeout: float = 180.0) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("A2PR_")}
        env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        offset = self.log_path.stat().st_size if self.log_path.exists() else 0
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "services.cli.main", "--log-level", "INFO", "learner", "serve",
                 "--port", str(self.port), "--metrics-port", str(self.metrics_port), "--root", str(self.root),
                 "--data-dir", str(self.data_dir), "--max-runs", "4", *(["--run-threads"] if self.run_threads else [])],
                stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True,
            )  # fmt: skip
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            text = self.log_path.read_bytes()[offset:].decode(errors="replace")
            if "learner listening on" in text and "metrics at" in text:
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.2)
        raise RuntimeError(f"the learner did not start:\n{self.log_path.read_text(errors='replace')[-3000:]}")

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def kill(self, sig: int = signal.SIGKILL) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, sig)
            self.proc.wait(60)

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(90)
        except subprocess.TimeoutExpired:
            self.kill()


def _make_dataset(path: Path, n: int) -> None:
    import h5py

    from a2pr_core.data.factory.smoke import random_hopper_arrays

    with h5py.File(path, "w") as f:
        for k, v in random_hopper_arrays(n, 0, horizon=50).items():
            f[k] = v


def _idle_connections(learner: _Learner, count: int, wait_s: float) -> dict[str, Any]:
    """Open ``count`` TCP connections (half send only the HTTP/2 preface) and wait for the learner
    to close them; its descriptors before, with them open, and after."""
    fds = lambda: len(os.listdir(f"/proc/{learner.pid}/fd"))  # noqa: E731
    before = fds()
    socks = []
    for i in range(count):
        s = socket.create_connection(("127.0.0.1", learner.port), timeout=10)
        if i % 2:
            s.sendall(PREFACE)
        s.setblocking(False)
        socks.append(s)
    time.sleep(0.5)
    held = fds()
    started = time.monotonic()
    closed: dict[int, float] = {}
    while len(closed) < count and time.monotonic() - started < wait_s:
        for i, s in enumerate(socks):
            if i in closed:
                continue
            try:
                if s.recv(65536) == b"":
                    closed[i] = time.monotonic() - started
            except BlockingIOError:
                pass
            except OSError:
                closed[i] = time.monotonic() - started
        time.sleep(0.2)
    time.sleep(0.5)
    after = fds()
    for s in socks:
        s.close()
    return {
        "connections": count,
        "learner_fds_before": before,
        "learner_fds_with_connections_open": held,
        "learner_fds_after": after,
        "closed_by_learner": len(closed),
        "last_closed_after_s": round(max(closed.values(), default=0.0), 1),
        "limits": "the learner's defaults (docs/reliability.md, 'Idle connections')",
    }


# ------------------------------------------------------------------------------------ readers


class _Readers:
    """WatchRun, ListRuns and ListEvaluations readers; what they saw and how long calls took."""

    def __init__(self, address: str, seed: int) -> None:
        self.address = address
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.rng = random.Random(seed)
        self.run_ids: list[str] = []
        self.list_latency: list[tuple[float, float]] = []  # (when, seconds)
        self.evals_latency: list[float] = []
        self.watch_latency: list[float] = []
        self.errors: Counter[str] = Counter()
        self.down_errors: Counter[str] = Counter()
        self.learner_down = threading.Event()
        self.down_until = 0.0  # errors until then count as the restart's (channels reconnect with backoff)
        self.list_steps: dict[str, list[int]] = defaultdict(list)
        self.watch_steps: list[tuple[str, list[int]]] = []
        self.threads = [
            threading.Thread(target=self._lister, name="soak-list", daemon=True),
            threading.Thread(target=self._evals, name="soak-evals", daemon=True),
            *(threading.Thread(target=self._watcher, name=f"soak-watch-{i}", daemon=True) for i in range(2)),
        ]

    def error(self, name: str, exc: Exception) -> None:
        """Count a failed call: as the restart's while the learner is down (and for the grace
        after it), else as an error."""
        code = getattr(exc, "code", None)
        key = f"{name}:{code().name if callable(code) else type(exc).__name__}"
        down = self.learner_down.is_set() or time.monotonic() < self.down_until
        with self.lock:
            (self.down_errors if down else self.errors)[key] += 1

    def _pick(self) -> str | None:
        with self.lock:
            return self.rng.choice(self.run_ids[-8:]) if self.run_ids else None

    def _lister(self) -> None:
        import grpc

        from a2pr.v1 import learner_pb2, learner_pb2_grpc

        with grpc.insecure_channel(self.address) as channel:
            stub = learner_pb2_grpc.LearnerStub(channel)
            while not self.stop.wait(0.1):
                t0 = time.perf_counter()
                try:
                    page = stub.ListRuns(learner_pb2.ListRunsRequest(page_size=100), timeout=30)
                except Exception as exc:  # any failure is counted
                    self.error("ListRuns", exc)
                    continue
                took = time.perf_counter() - t0
                with self.lock:
                    self.list_latency.append((time.monotonic(), took))
                    for run in page.runs:
                        self.list_steps[run.run_id].append(run.step)

    def _evals(self) -> None:
        from services.learner.client import LearnerClient

        with LearnerClient(self.address, timeout=30) as client:
            while not self.stop.wait(0.3):
                run_id = self._pick()
                if run_id is None:
                    continue
                t0 = time.perf_counter()
                try:
                    client.evaluations(run_id)
                except Exception as exc:  # any failure is counted
                    self.error("ListEvaluations", exc)
                    continue
                with self.lock:
                    self.evals_latency.append(time.perf_counter() - t0)

    def _watcher(self) -> None:
        from services.learner.client import LearnerClient

        with LearnerClient(self.address, timeout=30) as client:
            while not self.stop.wait(0.2):
                run_id = self._pick()
                if run_id is None:
                    continue
                steps: list[int] = []
                t0 = time.perf_counter()
                try:
                    for i, event in enumerate(client.watch(run_id, timeout=20)):
                        if i == 0:
                            with self.lock:
                                self.watch_latency.append(time.perf_counter() - t0)
                        if event.run is not None:
                            steps.append(event.run.step)
                        if event.progress is not None:
                            steps.append(event.progress.step)
                        if self.stop.is_set():
                            break
                except Exception as exc:  # a deadline after 20 s of watching is normal
                    if getattr(exc, "code", None) is None or exc.code().name != "DEADLINE_EXCEEDED":  # type: ignore[attr-defined]
                        self.error("WatchRun", exc)
                with self.lock:
                    self.watch_steps.append((run_id, steps))

    def start(self) -> None:
        for t in self.threads:
            t.start()

    def close(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(40)


# ---------------------------------------------------------------------------------- sampling


def _sample(learner: _Learner, ended: int, started: float, latencies: list[float]) -> dict[str, Any]:
    import urllib.request

    status = _proc_status(learner.pid)
    text = urllib.request.urlopen(learner.metrics_url, timeout=30).read().decode()
    lat = np.asarray(latencies) * 1e3
    return {
        "runs_ended": ended,
        "wall_s": round(time.monotonic() - started, 1),
        "learner_pid": learner.pid,
        "rss_mb": round(status["VmRSS"] / 1024, 1),
        "fds": len(os.listdir(f"/proc/{learner.pid}/fd")),
        "threads": status["Threads"],
        "children": _children(learner.pid),
        "metrics_kb": round(len(text.encode()) / 1024, 1),
        "series": sum(1 for line in text.splitlines() if line and not line.startswith("#")),
        "registry_kb": round(_registry_bytes(learner.root / "registry.sqlite") / 1024, 1),
        "list_runs_calls": len(latencies),
        "list_runs_p50_ms": round(float(np.percentile(lat, 50)), 2) if latencies else None,
        "list_runs_p99_ms": round(float(np.percentile(lat, 99)), 2) if latencies else None,
        "load_average_1m": round(os.getloadavg()[0], 2),
    }


def _registry_bytes(path: Path) -> int:
    """The registry's size as SQLite sees it (pages in use, the WAL's included): the files on
    disk lag and jump with WAL checkpoints."""
    import sqlite3

    conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=30)
    try:
        pages, size = conn.execute("PRAGMA page_count").fetchone()[0], conn.execute("PRAGMA page_size").fetchone()[0]
        return int(pages) * int(size)
    finally:
        conn.close()


def _growth(samples: list[dict[str, Any]]) -> dict[str, float | None]:
    """Least-squares slope of each figure against runs ended, per 100 runs."""
    out: dict[str, float | None] = {}
    x = np.asarray([s["runs_ended"] for s in samples], dtype=float)
    for key in GROWTH_BOUNDS:
        if len(samples) < 2 or np.ptp(x) == 0:
            out[key] = None
            continue
        y = np.asarray([s[key] for s in samples], dtype=float)
        out[key] = round(float(np.polyfit(x, y, 1)[0] * 100), 2)
    return out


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
        _make_dataset(data / DATASET, cfg.transitions)
        learner = _Learner(root, data, base / "learner.log", cfg.run_threads)
        learner.start()
        try:
            return _soak(cfg, learner, base, log)
        finally:
            learner.stop()


def _soak(cfg: SoakConfig, learner: _Learner, base: Path, log: Callable[[str], None]) -> dict[str, Any]:
    import ray

    from services.evaluator.driver import EvaluatorDriver, run_evaluator
    from services.learner.client import LearnerClient
    from services.records import RunState

    rng = random.Random(cfg.seed)
    started = time.monotonic()
    idle = None
    if cfg.idle_connections:
        idle = _idle_connections(learner, cfg.idle_connections, wait_s=30.0)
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
    readers = _Readers(learner.address, cfg.seed)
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
                samples.append(_sample(learner, ended, started, lat))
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
        samples.append(_sample(learner, ended_count(), started, lat))
        log(f"sample: {samples[-1]}")
    finally:
        readers.close()
        stop_evaluator.set()
        evaluator.join(60)
    invariants = _check(client, learner.root, run_ids, stopped, readers, cfg, errors)
    client.close()
    # Growth is fitted once the learner is past its warm-up after the restart: the telemetry of
    # the newest FINISHED_KEPT ended runs stays open by design, so the first runs add to it.
    after = samples[restart_at:]
    warm = [s for s in after if s["runs_ended"] >= (after[0]["runs_ended"] if after else 0) + WARM_UP_RUNS]
    growth = _growth(warm)
    bounds_ok = {k: (v is None or v <= GROWTH_BOUNDS[k][0]) for k, v in growth.items()}
    full = [s for s in after if s["runs_ended"] >= 100 and s["list_runs_calls"] > 0]
    latency_ok = True
    if len(full) >= 2:
        latency_ok = full[-1]["list_runs_p50_ms"] <= LATENCY_FACTOR * full[0]["list_runs_p50_ms"] + 10
    invariants["bounded_growth"] = {
        "ok": all(bounds_ok.values()),
        "per_100_runs": growth,
        "within": bounds_ok,
        "fitted_over": [s["runs_ended"] for s in warm],
    }
    invariants["list_runs_latency"] = {
        "ok": latency_ok,
        "rule": f"p50 at the last sample <= {LATENCY_FACTOR} x p50 at the first sample with 100 runs + 10 ms",
    }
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


def _stop_quietly(client: Any, run_id: str, readers: _Readers) -> None:
    try:
        client.stop(run_id)
    except Exception as exc:  # the learner may be restarting: counted
        readers.error("StopTraining", exc)


def _kill_and_restart(learner: _Learner, readers: _Readers, log: Callable[[str], None]) -> dict[str, Any]:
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


# ---------------------------------------------------------------------------------- invariants


def _check(
    client: Any,
    root: Path,
    run_ids: list[str],
    stopped: set[str],
    readers: _Readers,
    cfg: SoakConfig,
    errors: Counter[str],
) -> dict[str, dict[str, Any]]:
    from a2pr_core.checkpoint import list_checkpoints
    from services.records import EvalKind, RunState

    final = {RunState.COMPLETED, RunState.STOPPED}
    runs = {r.run_id: r for r in client.list(page_size=1000)}
    not_final = {i: runs[i].state.value for i in run_ids if i in runs and runs[i].state not in final}
    missing = [i for i in run_ids if i not in runs]
    lost: dict[str, list[int]] = {}
    duplicated: dict[str, list[Any]] = {}
    results_total = 0
    kinds = {EvalKind.RETURNS.value, EvalKind.VALUE.value}
    for run_id in run_ids:
        run = runs.get(run_id)
        if run is None:
            continue
        results, skipped = client.evaluations(run_id)
        results_total += len(results)
        keys = Counter((r.step, r.kind.value, r.noise_sigma) for r in results)
        dups = [k for k, n in keys.items() if n > 1]
        if dups:
            duplicated[run_id] = dups
        have: dict[int, set[str]] = defaultdict(set)
        for r in results:
            have[r.step].add(r.kind.value)
        scheduled = [
            s
            for s, _ in list_checkpoints(root / "runs" / run_id / "checkpoints")
            if s % cfg.checkpoint_every == 0 or s == run.last_checkpoint_step
        ]
        gaps = [s for s in scheduled if not (have[s] >= kinds or s in set(skipped))]
        if gaps:
            lost[run_id] = gaps
    backwards: list[dict[str, Any]] = []
    with readers.lock:
        for run_id, steps in readers.list_steps.items():
            if any(b < a for a, b in zip(steps, steps[1:], strict=False)):
                backwards.append({"reader": "ListRuns", "run": run_id, "steps": steps[:50]})
        for run_id, steps in readers.watch_steps:
            if any(b < a for a, b in zip(steps, steps[1:], strict=False)):
                backwards.append({"reader": "WatchRun", "run": run_id, "steps": steps[:50]})
        watched = len(readers.watch_steps)
        other_errors = dict(readers.errors + errors)
    return {
        "every_run_final": {
            "ok": not not_final and not missing,
            "runs": len(run_ids),
            "states": dict(Counter(runs[i].state.value for i in run_ids if i in runs)),
            "not_final": not_final,
            "missing": missing,
        },
        "no_evaluation_lost_or_duplicated": {
            "ok": not lost and not duplicated,
            "results": results_total,
            "lost": lost,
            "duplicated": duplicated,
        },
        "step_never_decreases": {
            "ok": not backwards,
            "list_runs_runs_seen": len(readers.list_steps),
            "watch_streams": watched,
            "backwards": backwards[:10],
        },
        "no_errors_but_while_the_learner_was_down": {"ok": not other_errors, "errors": other_errors},
    }


# ------------------------------------------------------------------------------------- plot


def plot_soak(result: dict[str, Any], path: Path) -> None:
    """One PNG: each sampled figure against runs ended, the learner's restart marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    samples = result["samples"]
    panels = [
        ("rss_mb", "learner RSS (MB)"),
        ("fds", "open file descriptors"),
        ("threads", "threads"),
        ("series", "/metrics series"),
        ("metrics_kb", "/metrics size (KB)"),
        ("registry_kb", "registry on disk (KB)"),
        (("list_runs_p50_ms", "list_runs_p99_ms"), "ListRuns page of 100 (ms): p50, p99"),
    ]
    fig, axes = plt.subplots(2, 4, figsize=(16, 7))
    restart = result.get("samples_after_restart_from", 0)
    for ax, (key, title) in zip(axes.flat, panels, strict=False):
        for k in key if isinstance(key, tuple) else (key,):
            points = [(s["runs_ended"], s[k]) for s in samples if s[k] is not None]
            ax.plot([p[0] for p in points], [p[1] for p in points], marker="o", label=k)
        if 0 < restart < len(samples):
            ax.axvline(samples[restart]["runs_ended"], color="grey", linestyle=":", label="after the learner restart")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("runs ended")
        ax.set_ylim(bottom=0)
    axes.flat[0].legend(fontsize=7)
    axes.flat[6].legend(fontsize=7)
    axes.flat[7].axis("off")
    verdict = "all invariants hold" if result["ok"] else "INVARIANTS FAILED"
    axes.flat[7].text(
        0.0,
        0.5,
        f"a2pr bench soak\n{result['runs_started']} runs, {result['wall_s']:.0f} s\n{verdict}\n"
        + "\n".join(f"{k}: {v}/100 runs" for k, v in result["invariants"]["bounded_growth"]["per_100_runs"].items()),
        fontsize=9,
        va="center",
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
