"""A stop asked for (SIGINT/SIGTERM to `a2pr suite run`) loses no training: every cell in
progress checkpoints at the step it reached, nothing is published for it, no other cell starts,
and the same command resumes it into exactly the run an uninterrupted one gives."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from a2pr_core.checkpoint import list_checkpoints, load_checkpoint
from a2pr_core.experiments import budget
from a2pr_core.experiments.results_tree import cell_dir, lock_holder, result_dir
from a2pr_core.experiments.runner import SuiteStopped, run_suite
from a2pr_core.experiments.suites import PROFILES, get_suite

REPO = Path(__file__).resolve().parents[3]
SUITE = get_suite("maze")
PROFILE = replace(
    PROFILES["quick"], steps=200, seeds=(0, 1), dataset_size=3000, eval_every=100, eval_episodes=2, mc_states=2
)


def td3bc_cells(steps: int = 200, profile=PROFILE) -> list:
    return [replace(c, steps=steps) for c in SUITE.cells(profile) if c.arm.label == "td3bc"]


class StopAfter:
    """A stop event that reads as set from its ``n + 1``-th look on (the runner looks once
    before each cell, the training loop once before each step)."""

    def __init__(self, n: int) -> None:
        self.n, self.looks = n, 0

    def is_set(self) -> bool:
        self.looks += 1
        return self.looks > self.n


def final_params(work: Path) -> dict[str, torch.Tensor]:
    ckpt = load_checkpoint(list_checkpoints(work / "checkpoints")[-1][1])
    return {f"{n}.{k}": v for n, m in ckpt.algorithm.networks.items() for k, v in m.state_dict().items()}


def test_a_stopped_cell_checkpoints_where_it_stood_and_resumes_into_the_uninterrupted_run(tmp_path, monkeypatch):
    monkeypatch.setenv("A2PR_DATA_DIR", str(tmp_path / "data"))
    cells = td3bc_cells()
    stopped_root, results = tmp_path / "suites", tmp_path / "results"
    with pytest.raises(SuiteStopped) as err:
        # one look before the cell, then 60 steps
        run_suite(SUITE, PROFILE, stopped_root, cells=cells, results_root=results, stop_event=StopAfter(61))
    first, second = cells
    assert err.value.stopped == [f"{first.key} at step 60"]
    assert "run the same command to resume" in str(err.value)
    work = cell_dir(stopped_root, SUITE, PROFILE, first)
    assert [s for s, _ in list_checkpoints(work / "checkpoints")] == [60]
    assert not (result_dir(results, SUITE, PROFILE, first) / "result.json").exists()
    assert not cell_dir(stopped_root, SUITE, PROFILE, second).exists()  # never started

    resumed = run_suite(SUITE, PROFILE, stopped_root, cells=cells, results_root=results)
    straight = run_suite(SUITE, PROFILE, tmp_path / "straight", cells=cells, results_root=tmp_path / "r2")
    assert [r["steps"] for r in resumed] == [200, 200]
    for cell in cells:
        a = final_params(cell_dir(stopped_root, SUITE, PROFILE, cell))
        b = final_params(cell_dir(tmp_path / "straight", SUITE, PROFILE, cell))
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), cell.key
    by_key = {(r["seed"]): r for r in straight}
    for r in resumed:
        assert r["final10_mean"] == by_key[r["seed"]]["final10_mean"]
    # the ledger names each process that trained a cell and where it started
    commit = straight[0]["commit"]
    assert [r["runs"] for r in resumed] == [
        [{"from_step": 0, "commit": commit}, {"from_step": 60, "commit": commit}],
        [{"from_step": 0, "commit": commit}],
    ]
    assert [r["runs"] for r in straight] == [[{"from_step": 0, "commit": commit}]] * 2


HOLD = """
import sys, time
from pathlib import Path
from a2pr_core.experiments.results_tree import cell_lock
with cell_lock(Path(sys.argv[1])):
    print("held", flush=True)
    time.sleep(600)
"""


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_cell_another_process_trains_is_skipped_and_free_again_once_it_dies(tmp_path, monkeypatch, jobs):
    """Two `a2pr suite run`s on one work tree (one chain per core) never train a cell twice:
    while another process holds a cell's lock, this one skips it and trains the rest; `suite
    plan` names the holder. A holder that is killed leaves no stale lock: the next run trains it."""
    monkeypatch.setenv("A2PR_DATA_DIR", str(tmp_path / "data"))
    cells = td3bc_cells()
    first, second = cells
    root, results = tmp_path / "suites", tmp_path / "results"
    held = cell_dir(root, SUITE, PROFILE, first)
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(held)], cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "held\n"
        assert lock_holder(held) == str(holder.pid)
        got = run_suite(SUITE, PROFILE, root, cells=cells, jobs=jobs, results_root=results)
        assert [r["seed"] for r in got] == [second.seed]
        assert not (held / "checkpoints").exists() and not (result_dir(results, SUITE, PROFILE, first)).exists()
        rows = budget.progress(PROFILE, budget.load_rates(), results, ["maze"], work_root=root)
        assert [(c["cell"], c["step"], c["pid"]) for c in rows[0]["in_progress"]] == [(first.key, 0, str(holder.pid))]
    finally:
        holder.kill()
        holder.wait()
    assert lock_holder(held) is None
    again = run_suite(SUITE, PROFILE, root, cells=cells, jobs=jobs, results_root=results)
    assert sorted(r["seed"] for r in again) == [first.seed, second.seed]


def test_a_stop_before_any_cell_starts_none(tmp_path, monkeypatch):
    monkeypatch.setenv("A2PR_DATA_DIR", str(tmp_path / "data"))
    with pytest.raises(SuiteStopped, match="no cell was in progress"):
        run_suite(SUITE, PROFILE, tmp_path / "suites", cells=td3bc_cells(), stop_event=StopAfter(0))
    assert not (tmp_path / "suites").exists()


def test_worker_processes_stop_too(tmp_path, monkeypatch):
    """--jobs 2: the stop reaches the pool's workers through a process-shared event; each cell
    in progress is checkpointed at the step it reached and nothing of it is published."""
    monkeypatch.setenv("A2PR_DATA_DIR", str(tmp_path / "data"))
    profile = replace(PROFILE, eval_every=1000)
    cells = td3bc_cells(100_000, profile)  # far longer than the test: the stop is what ends them
    stop = threading.Event()
    root = tmp_path / "suites"

    def stop_once_training() -> None:
        deadline = time.monotonic() + 120
        metrics = [cell_dir(root, SUITE, profile, c) / "metrics.jsonl" for c in cells]
        while time.monotonic() < deadline and not all(m.exists() and m.stat().st_size for m in metrics):
            time.sleep(0.2)
        stop.set()

    threading.Thread(target=stop_once_training, daemon=True).start()
    with pytest.raises(SuiteStopped) as err:
        run_suite(SUITE, profile, root, cells=cells, jobs=2, results_root=tmp_path / "results", stop_event=stop)
    assert sorted(w.split(" at step ")[0] for w in err.value.stopped) == sorted(c.key for c in cells)
    for where, cell in zip(sorted(err.value.stopped), sorted(cells, key=lambda c: c.key)):
        step = int(where.split(" at step ")[1])
        assert 0 < step < 100_000
        assert list_checkpoints(cell_dir(root, SUITE, profile, cell) / "checkpoints")[-1][0] == step
        assert not (result_dir(tmp_path / "results", SUITE, profile, cell) / "result.json").exists()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_the_cli_checkpoints_on_a_signal_and_exits_130(tmp_path, sig):
    env = {**os.environ, "A2PR_DATA_DIR": str(tmp_path / "data"), "OMP_NUM_THREADS": "1"}
    root = tmp_path / "suites"
    cmd = [sys.executable, "-m", "services.cli.main", "suite", "run", "maze", "--profile", "quick"]
    cmd += ["--arms", "td3bc", "--seeds", "0", "--steps", "50000", "--root", str(root)]
    cmd += ["--results", str(tmp_path / "results")]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        work = root / "maze" / "quick" / "td3bc" / "maze" / "s0"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (
            (work / "metrics.jsonl").exists() and (work / "metrics.jsonl").stat().st_size
        ):
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.2)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    line = [x for x in err.splitlines() if x.startswith("a2pr suite run: maze: stopped on request:")]
    assert line, err
    step = int(line[0].split("td3bc/maze/s0 at step ")[1].split(";")[0])
    assert list_checkpoints(work / "checkpoints")[-1][0] == step >= 1000
    assert json.loads((work / "metrics.jsonl").read_text().splitlines()[-1])["step"] <= step
    assert not (tmp_path / "results").exists() or not list((tmp_path / "results").rglob("result.json"))
