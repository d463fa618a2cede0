"""The learner under ``a2pr bench soak`` (``services.cli.bench_soak``) and what watches it: the
``a2pr learner serve`` subprocess (restartable on the same root and port), the soak's dataset,
the idle connections opened before the runs, the reader threads (``WatchRun``, ``ListRuns``,
``ListEvaluations``) and the samples of the learner's resources."""

from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"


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


class SoakLearner:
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


def make_dataset(path: Path, n: int) -> None:
    import h5py

    from a2pr_core.data.factory.smoke import random_hopper_arrays

    with h5py.File(path, "w") as f:
        for k, v in random_hopper_arrays(n, 0, horizon=50).items():
            f[k] = v


def open_idle_connections(learner: SoakLearner, count: int, wait_s: float) -> dict[str, Any]:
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


class Readers:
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


def sample(learner: SoakLearner, ended: int, started: float, latencies: list[float]) -> dict[str, Any]:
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
