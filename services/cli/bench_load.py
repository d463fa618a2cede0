"""``a2pr bench load``: the learner under load, as JSON (figures only, never asserted in tests).

A learner (``a2pr learner serve`` in a subprocess on 127.0.0.1, or the one at ``--target
HOST:PORT``) trains one run, in a process of its own. For ``--duration`` seconds per phase, in
the order no load / load / no load (A/B/A, so a busy shared machine shows up as a difference
between the two A phases):

- ``--clients`` threads loop over ``GetRun``, ``ListRuns`` and ``WatchRun`` (time to the first
  event, the run's snapshot; then the stream is cancelled), ``--reads-per-second`` of them
  together (0: as fast as they answer);
- ``--evaluators`` threads follow the run's checkpoint stream (``StreamCheckpoints`` with
  ``latest_only``, as evaluators do) and reassemble every checkpoint.

Reported: per-RPC latency percentiles (ms), checkpoint delivery (write -> fully received),
errors by status code (should be zero), and training steps/s in each phase, per wall second
and per CPU second of the run's process (found by the ``metrics.jsonl`` it holds open: only
for a learner on this machine) and of the learner process (the server alone now).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from services.cli.options import add_json_out, add_run_threads, train_setting_arguments


def add_load_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``load`` to ``a2pr bench``'s sub-commands (``services.cli.bench``)."""
    p = sub.add_parser(
        "load",
        help="learner latency and training speed under concurrent clients and evaluators",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--clients", type=int, default=8, help="GetRun/ListRuns/WatchRun client threads (default: 8)")
    # Not a2pr up's --evaluators (Ray actors): threads that only receive checkpoints.
    p.add_argument("--evaluators", type=int, default=2, help="checkpoint-stream followers (default: 2)")
    p.add_argument(
        "--reads-per-second",
        type=float,
        default=1000.0,
        help="GetRun+ListRuns calls per second of all clients together (default: 1000; 0: unpaced)",
    )
    p.add_argument("--duration", type=float, default=20.0, help="seconds per phase (default: 20)")
    p.add_argument(
        "--target",
        default=None,
        metavar="HOST:PORT",
        help="load this running learner instead of starting one (it needs --dataset or the task's "
        "factory dataset; tokens and TLS from $A2PR_TOKEN_FILE, $A2PR_TLS_CA, ...)",
    )
    add_run_threads(p, note="the started learner, for comparison (a2pr learner serve --run-threads)")
    # The training run's settings, as a2pr train defines them, with a small run's defaults.
    train_setting_arguments(p, ["task"], defaults={"task": "hopper-random"})
    p.add_argument(
        "--dataset",
        default=None,
        help="dataset of the run (default: a generated Hopper dataset; with --target: the task's name)",
    )
    # By hand: TrainConfig's --algo would refuse an unknown name at parse time (exit 2), where this
    # command has always passed it on to the learner.
    p.add_argument("--algo", default="td3bc", help="algorithm of the training run (default: td3bc)")
    p.add_argument("--batch-size", type=int, default=256, help="training batch size (default: 256)")
    train_setting_arguments(p, ["checkpoint_every"], defaults={"checkpoint_every": 200})
    p.add_argument("--transitions", type=int, default=2000, help="size of the generated Hopper dataset (default: 2000)")
    add_json_out(p)
    p.set_defaults(func=cmd_load)


def _percentiles(values: list[float]) -> dict[str, float | int]:
    if not values:
        return {"count": 0}
    a = np.asarray(values) * 1e3
    return {
        "count": len(values),
        "p50_ms": round(float(np.percentile(a, 50)), 3),
        "p95_ms": round(float(np.percentile(a, 95)), 3),
        "p99_ms": round(float(np.percentile(a, 99)), 3),
        "max_ms": round(float(a.max()), 3),
    }


def _make_dataset(path: Path, n: int, seed: int = 0) -> None:
    """Random-action Hopper-v5 transitions in D4RL layout."""
    import h5py

    from a2pr_core.data.factory.smoke import random_hopper_arrays

    with h5py.File(path, "w") as f:
        for k, v in random_hopper_arrays(n, seed, horizon=100).items():
            f[k] = v


class _Learner:
    def __init__(self, root: Path, data_dir: Path, log_path: Path, run_threads: bool = False) -> None:
        env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        env.pop("A2PR_TOKEN", None)
        env.pop("A2PR_WRITE_TOKEN", None)
        self.log_path = log_path
        with open(log_path, "wb") as log:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "services.cli.main",
                    "learner",
                    "serve",
                    "--port",
                    "0",
                    "--metrics-port",
                    "-1",
                    "--root",
                    str(root),
                    "--data-dir",
                    str(data_dir),
                    "--no-resume",
                    *(["--run-threads"] if run_threads else []),
                ],
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
                start_new_session=True,
            )
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            m = re.search(r"learner listening on \S+:(\d+)", log_path.read_text(errors="replace"))
            if m:
                self.address = f"127.0.0.1:{m.group(1)}"
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.1)
        self.close()
        raise RuntimeError(f"the learner did not start:\n{log_path.read_text(errors='replace')[-2000:]}")

    def close(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)


class _Load:
    """Client and evaluator threads against one run; latencies and errors per RPC."""

    def __init__(self, address: str, run_id: str, clients: int, evaluators: int, reads_per_second: float = 0.0) -> None:
        self.address, self.run_id = address, run_id
        # Each client's share of the paced reads: one read every `interval` seconds (0: unpaced).
        self.interval = clients / reads_per_second if reads_per_second > 0 and clients > 0 else 0.0
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.latency: dict[str, list[float]] = {"GetRun": [], "ListRuns": [], "WatchRun": []}
        self.delivery: list[float] = []
        self.checkpoint_bytes = 0
        self.checkpoints = 0
        self.errors: Counter[str] = Counter()
        self.threads = [threading.Thread(target=self._client, daemon=True) for _ in range(clients)]
        self.threads += [threading.Thread(target=self._evaluator, daemon=True) for _ in range(evaluators)]

    def _record(self, name: str, seconds: float) -> None:
        with self.lock:
            self.latency[name].append(seconds)

    def _error(self, name: str, exc: Exception) -> None:
        code = getattr(exc, "code", None)
        with self.lock:
            self.errors[f"{name}:{code().name if callable(code) else type(exc).__name__}"] += 1

    def _client(self) -> None:
        from services.learner.client import LearnerClient

        with LearnerClient(self.address, timeout=30) as client:
            while not self.stop.is_set():
                # A dashboard: a watch held for a second (latency: to its first event, the
                # snapshot), then reads; GetRun and ListRuns as fast as they answer.
                name = "WatchRun"
                started = time.perf_counter()
                watch = client.watch(self.run_id, timeout=30)
                try:
                    first = next(watch)
                    if first.run is None:
                        raise RuntimeError("WatchRun: the first event is not the run snapshot")
                    self._record("WatchRun", time.perf_counter() - started)
                    held_until = time.perf_counter() + 1.0
                    next_at = time.perf_counter()
                    while time.perf_counter() < held_until and not self.stop.is_set():
                        for name, call in (("GetRun", lambda: client.get(self.run_id)), ("ListRuns", client.list)):
                            t0 = time.perf_counter()
                            call()
                            self._record(name, time.perf_counter() - t0)
                            if self.interval:
                                next_at += self.interval
                                time.sleep(max(0.0, next_at - time.perf_counter()))
                except Exception as exc:  # any failure is counted and reported
                    self._error(name, exc)
                finally:
                    watch.close()

    def _evaluator(self) -> None:
        from services.learner.client import LearnerClient

        next_step = 0
        with LearnerClient(self.address, timeout=30) as client:
            while not self.stop.is_set():
                opened = time.time()
                stream = client.stream_checkpoints(self.run_id, from_step=next_step, latest_only=True)
                try:
                    for blob in stream:
                        received = time.time()
                        with self.lock:
                            # delivery: written -> received, for checkpoints written while following
                            if blob.info is not None and blob.info.written_at >= opened:
                                self.delivery.append(received - blob.info.written_at)
                            self.checkpoints += 1
                            self.checkpoint_bytes += len(blob.data)
                        next_step = blob.step + 1
                        if self.stop.is_set():
                            break
                except Exception as exc:  # any failure is counted and reported
                    if not self.stop.is_set():
                        self._error("StreamCheckpoints", exc)
                finally:
                    stream.close()

    def start(self) -> None:
        self.started_at = time.perf_counter()
        for t in self.threads:
            t.start()

    def close(self) -> None:
        if not self.stop.is_set():
            self.stopped_at = time.perf_counter()
        self.stop.set()


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process so far (all its threads)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _run_process_pid(run_id: str, timeout: float = 60.0) -> int | None:
    """The pid of the process that trains ``run_id`` on this machine: the one holding its
    ``runs/<run_id>/metrics.jsonl`` open (None: not here, e.g. a remote --target)."""
    suffix = f"/runs/{run_id}/metrics.jsonl"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for entry in os.listdir("/proc") if os.path.isdir("/proc") else ():
            if not entry.isdigit():
                continue
            try:
                for fd in os.listdir(f"/proc/{entry}/fd"):
                    if os.readlink(f"/proc/{entry}/fd/{fd}").endswith(suffix):
                        return int(entry)
            except OSError:
                continue
        time.sleep(0.5)
    return None


def _phase(client: Any, run_id: str, duration: float, pids: dict[str, int | None]) -> dict[str, float | None]:
    """Training steps per wall second and per CPU second of the run's process and of the
    learner's (None where the process is not on this machine)."""
    cpu0 = {k: _cpu_seconds(p) if p else None for k, p in pids.items()}
    first, t0 = client.get(run_id), time.perf_counter()
    time.sleep(duration)
    last, t1 = client.get(run_id), time.perf_counter()
    cpu1 = {k: _cpu_seconds(p) if p else None for k, p in pids.items()}
    steps = last.step - first.step
    out: dict[str, float | None] = {"steps_per_second": round(steps / (t1 - t0), 1)}
    for k in pids:
        start, end = cpu0[k], cpu1[k]
        used = end - start if start is not None and end is not None else None
        out[f"steps_per_{k}_cpu_second"] = round(steps / max(used, 1e-9), 1) if used is not None else None
        out[f"{k}_cpu_share"] = round(used / (t1 - t0), 3) if used is not None else None
    return out


def cmd_load(args: argparse.Namespace) -> int:
    from services.learner.client import LearnerClient

    with tempfile.TemporaryDirectory(prefix="a2pr-bench-load-") as tmp:
        tmp_path = Path(tmp)
        learner: _Learner | None = None
        if args.target:
            address, dataset = args.target, args.dataset or args.task
        else:
            (tmp_path / "data").mkdir()
            _make_dataset(tmp_path / "data" / "bench-hopper.hdf5", args.transitions)
            learner = _Learner(tmp_path / "root", tmp_path / "data", tmp_path / "learner.log", args.run_threads)
            address, dataset = learner.address, args.dataset or "bench-hopper.hdf5"
        load: _Load | None = None
        try:
            with LearnerClient(address) as client:
                run = client.start(
                    args.algo,
                    args.task,
                    100_000_000,
                    dataset=dataset,
                    overrides={"batch_size": args.batch_size},
                    checkpoint_every=args.checkpoint_every,
                    log_every=10,
                )
                for event in client.watch(run.run_id):  # warm up: training has started
                    if event.progress is not None:
                        break
                pids = {
                    "run_process": _run_process_pid(run.run_id, timeout=5 if args.target else 60),
                    "learner": learner.proc.pid if learner is not None else None,
                }
                if pids["run_process"] == pids["learner"]:  # a learner with --run-threads
                    pids["run_process"] = None
                before = _phase(client, run.run_id, args.duration, pids)
                load = _Load(address, run.run_id, args.clients, args.evaluators, args.reads_per_second)
                load.start()
                time.sleep(min(2.0, args.duration / 4))  # let every thread get going
                under = _phase(client, run.run_id, args.duration, pids)
                load.close()
                for t in load.threads:
                    t.join(35)
                time.sleep(min(2.0, args.duration / 4))
                after = _phase(client, run.run_id, args.duration, pids)
                client.stop(run.run_id)
        finally:
            if load is not None:
                load.close()
            if learner is not None:
                learner.close()
    assert load is not None

    def ratio(key: str) -> float | None:
        first, loaded, last = before[key], under[key], after[key]
        if first is None or last is None or loaded is None:
            return None
        baseline = (first + last) / 2
        return round(loaded / baseline, 3) if baseline else None

    result = {
        "benchmark": "load",
        "command": "a2pr bench load " + " ".join(sys.argv[3:]) if sys.argv[1:3] == ["bench", "load"] else None,
        "setup": {
            "target": args.target,
            "run_threads": args.run_threads,
            "clients": args.clients,
            "evaluators": args.evaluators,
            "reads_per_second_asked": args.reads_per_second,
            "duration_s_per_phase": args.duration,
            "algo": args.algo,
            "batch_size": args.batch_size,
            "checkpoint_every": args.checkpoint_every,
            "cpus": os.cpu_count(),
            "load_average_1m": round(os.getloadavg()[0], 2),
        },
        "latency": {name: _percentiles(v) for name, v in load.latency.items()},
        "requests_per_second": round(
            sum(len(v) for v in load.latency.values()) / (load.stopped_at - load.started_at), 1
        ),
        "reads_per_second": round(
            sum(len(load.latency[k]) for k in ("GetRun", "ListRuns")) / (load.stopped_at - load.started_at), 1
        ),
        "checkpoint_stream": {
            "checkpoints_received": load.checkpoints,
            "mb": round(load.checkpoint_bytes / 1e6, 1),
            "delivery": _percentiles(load.delivery),
        },
        "errors": dict(load.errors),
        "error_count": sum(load.errors.values()),
        "training": {
            "without_load_before": before,
            "with_load": under,
            "without_load_after": after,
            "with_load_over_without": {
                "wall": ratio("steps_per_second"),
                "per_run_process_cpu_second": ratio("steps_per_run_process_cpu_second"),
                "per_learner_cpu_second": ratio("steps_per_learner_cpu_second"),
            },
        },
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
    return 0 if result["error_count"] == 0 else 1
