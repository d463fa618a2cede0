"""The results tree of the suites and the work root beside it: where a cell's files go, the
lock that keeps two processes off one cell, publishing a finished cell's small outputs into
``results/``, and committing them to git with a message that says what the cell was.

``runner`` trains the cells; this module only places, locks, publishes and commits them.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from a2pr_core.data.paths import atomic_path
from a2pr_core.experiments.suites import Cell, Profile, Suite

log = logging.getLogger(__name__)


REPO = Path(__file__).resolve().parents[2]


RESULTS_ROOT = REPO / "results"


METRICS_KEPT_LINES = 200
"""A published ``metrics.jsonl`` keeps at most this many lines, evenly spaced, the last included."""


PUBLISHED_FILES = ("config.json", "evals.jsonl", "trajectories.json")


class CellBusy(Exception):
    """Another process trains the cell (it holds ``cell_lock``): this one skips it."""


def git_commit(cwd: Path | None = None, mark_dirty: bool = False) -> str:
    """HEAD's short hash; ``mark_dirty``: with ``+dirty`` when tracked code (a2pr_core,
    services) differs from HEAD, so a result never claims a commit it was not trained at."""
    where = cwd or Path(__file__).resolve().parent
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=where, check=True
        ).stdout.strip()
        if mark_dirty:
            top = subprocess.run(
                ["git", "rev-parse", "--show-toplevel"], capture_output=True, text=True, cwd=where, check=True
            ).stdout.strip()
            changed = subprocess.run(
                ["git", "status", "--porcelain", "--untracked-files=no", "--", "a2pr_core", "services"],
                capture_output=True,
                text=True,
                cwd=top,
                check=True,
            ).stdout.strip()
            if changed:
                head += "+dirty"
        return head
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


_CODE_COMMIT: str | None = None


def code_commit() -> str:
    """The commit of the code this process runs: read once, when the process's first cell
    starts (a later read would name whatever the checkout moved to meanwhile)."""
    global _CODE_COMMIT
    if _CODE_COMMIT is None:
        _CODE_COMMIT = git_commit(mark_dirty=True)
    return _CODE_COMMIT


def cell_dir(root: Path, suite: Suite, profile: Profile, cell: Cell) -> Path:
    return Path(root) / suite.name / profile.name / cell.key


def result_dir(results_root: Path, suite: Suite, profile: Profile, cell: Cell) -> Path:
    """``results/<profile>/<suite>/<arm>/<task>/seed_<n>``: a finished cell's small outputs."""
    return Path(results_root) / profile.name / suite.name / cell.arm.label / cell.task / f"seed_{cell.seed}"


def is_done(path: Path) -> bool:
    return (path / "result.json").is_file()


LOCK_FILE = ".lock"


def _holder_pid(fd: int) -> str:
    """The pid the lock's holder wrote into the lock file (``cell_lock``)."""
    return os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"


@contextlib.contextmanager
def cell_lock(out: Path) -> Iterator[None]:
    """Hold the work directory ``out`` while this process trains (or publishes) its cell, so
    that a second ``a2pr suite run`` on the same work tree, such as another core's chain,
    skips the cell (``CellBusy``, naming the holder's pid) instead of training it into the
    same files. An advisory ``flock``: the kernel drops it when the holder dies, so a crash
    or a kill leaves no stale lock behind."""
    out.mkdir(parents=True, exist_ok=True)
    fd = os.open(out / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise CellBusy(f"{out}: in progress in another process (pid {_holder_pid(fd)})") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock


def lock_holder(out: Path) -> str | None:
    """The pid (as written by its holder) of the process holding ``out``'s ``cell_lock``, or
    None when no process holds it (nothing is taken: a free lock is released at once)."""
    try:
        fd = os.open(out / LOCK_FILE, os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _holder_pid(fd)
        return None
    finally:
        os.close(fd)


def thin_lines(lines: list[str], keep: int = METRICS_KEPT_LINES) -> list[str]:
    """At most ``keep`` of ``lines``, evenly spaced, the first and last included."""
    if len(lines) <= keep:
        return list(lines)
    idx = np.unique(np.linspace(0, len(lines) - 1, keep).round().astype(int))
    return [lines[i] for i in idx]


def publish_cell(work: Path, dest: Path) -> dict[str, Any]:
    """Copy a finished run's small outputs from its work directory into the results tree;
    ``result.json`` is written last, so its presence marks the published cell complete."""
    import shutil

    if not is_done(work):
        raise ValueError(f"publish: {work} has no result.json (the run has not finished)")
    dest.mkdir(parents=True, exist_ok=True)
    for name in PUBLISHED_FILES:
        if (work / name).is_file():
            with atomic_path(dest / name) as tmp:
                shutil.copyfile(work / name, tmp)
    if (work / "metrics.jsonl").is_file():
        lines = [x for x in (work / "metrics.jsonl").read_text().splitlines() if x.strip()]
        with atomic_path(dest / "metrics.jsonl") as tmp:
            tmp.write_text("".join(x + "\n" for x in thin_lines(lines)))
    with atomic_path(dest / "result.json") as tmp:
        shutil.copyfile(work / "result.json", tmp)
    return json.loads((dest / "result.json").read_text())


def check_same_length(path: Path, cell: Cell) -> None:
    """A finished result under ``path`` must be of ``cell``'s length: a short smoke run
    (``--steps``) in the same tree would otherwise pass for the real cell."""
    if is_done(path):
        steps = json.loads((path / "result.json").read_text()).get("steps")
        if steps != cell.steps:
            raise ValueError(
                f"{path}: holds a finished {steps}-step run, but cell {cell.key} of "
                f"{cell.suite}/{cell.profile.name} is {cell.steps} steps; move it away or use "
                "another --root/--results"
            )


def git_commit_cell(path: Path, message: str) -> bool:
    """``git add`` and commit ``path`` (a cell's folder, or a profile's to sweep in cells an
    earlier commit missed) alone (``git commit -- PATH``: whatever else is staged stays staged,
    uncommitted). False, with a log line, when git refuses (a lock held by another git)."""
    top = subprocess.run(
        ["git", "rev-parse", "--show-toplevel"],
        capture_output=True,
        text=True,
        cwd=path if path.is_dir() else path.parent,
    )
    if top.returncode != 0:
        log.warning("not committing %s: not in a git work tree", path)
        return False
    for cmd in (["git", "add", "--", str(path)], ["git", "commit", "-q", "-m", message, "--", str(path)]):
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=top.stdout.strip())
        if proc.returncode != 0:
            log.warning("%s failed: %s", " ".join(cmd[:2]), proc.stderr.strip() or proc.stdout.strip())
            return False
    return True


def commit_message(res: dict[str, Any]) -> str:
    """The commit message for a finished cell's results folder: where it lives, the code that
    trained it (each run and the step it started from, when it was resumed) and its compute."""
    runs = res.get("runs")
    if runs is None:  # finished before runs were recorded: the finishing process's commit
        trained = f"trained at {res.get('commit')}"
    elif len(runs) == 1:
        trained = f"trained at {runs[0]['commit']} in one go"
    else:
        trained = "trained at " + ", ".join(
            f"{r['commit'] or 'an unrecorded commit'} from step {r['from_step']}" for r in runs
        )
    cpu = res.get("cpu_hours")
    hours = f"{res.get('core_hours', 0.0):.2f} core-hours" + ("" if cpu is None else f", {cpu:.2f} CPU hours")
    where = f"{res['profile']}/{res['suite']}/{res['arm']}/{res['task']}/seed_{res['seed']}"
    return f"results: {where} ({trained}, {hours})"


def uncommitted_cells(results_root: Path, profile: Profile) -> list[Path]:
    """Finished cells (``result.json`` present) of ``profile`` under ``results_root`` with files
    git does not have committed yet (new or changed), in path order."""
    base = Path(results_root) / profile.name
    if not base.is_dir():
        return []
    proc = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=all", "--", "."],
        capture_output=True,
        text=True,
        cwd=base,
    )
    if proc.returncode != 0:
        raise ValueError(f"{base}: git status failed: {proc.stderr.strip() or proc.stdout.strip()}")
    top = Path(
        subprocess.run(["git", "rev-parse", "--show-toplevel"], capture_output=True, text=True, cwd=base).stdout.strip()
    )
    cells = set()
    for line in proc.stdout.splitlines():
        path = (top / line[3:].strip().strip('"')).resolve()
        # results/<profile>/<suite>/<arm>/<task>/seed_<n>/FILE
        rel = path.relative_to(base.resolve()).parts
        if len(rel) >= 5 and rel[3].startswith("seed_"):
            cell = base / Path(*rel[:4])
            if is_done(cell):
                cells.add(cell)
    return sorted(cells)
