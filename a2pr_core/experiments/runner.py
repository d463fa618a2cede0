"""Run a suite's cells, resumably: a finished cell (``result.json`` present) is not run again,
an interrupted one resumes from its last checkpoint (the Trainer does that). A stop asked for
(``stop_event``; ``a2pr suite run`` sets it on SIGINT/SIGTERM) checkpoints each cell in
progress at the step it reached and ends the suite with ``SuiteStopped``.

Two trees: the *work* root holds each run's directory (checkpoints, full logs; not in git),
and the *results* root (``results/`` in the repository) holds each finished cell's small
outputs, one folder per profile, suite, arm, task and seed (``result_dir``): ``result.json``,
``evals.jsonl``, a thinned ``metrics.jsonl``, ``config.json`` and, for the maze,
``trajectories.json``. A cell whose results folder has ``result.json`` is finished, wherever
the work root is; ``a2pr suite report`` reads the results tree alone. Where each file goes, the
cell lock and publishing are ``results_tree``; what a cell records as it trains, ``cell_records``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import multiprocessing as mp
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from a2pr_core.data.paths import atomic_path
from a2pr_core.experiments.cell_records import (
    CellClock,
    TrajectoryRecorder,
    collect_trajectories,
    maze_trajectories,
)
from a2pr_core.experiments.results_tree import (
    RESULTS_ROOT,
    CellBusy,
    cell_dir,
    cell_lock,
    check_same_length,
    code_commit,
    is_done,
    publish_cell,
    result_dir,
)
from a2pr_core.experiments.suites import Cell, Profile, Suite
from a2pr_core.training import TrainingCallbacksBase

log = logging.getLogger(__name__)


class CellStopped(Exception):
    """A cell stopped by a stop request, checkpointed at ``step`` (the same command resumes it)."""

    def __init__(self, key: str, step: int) -> None:
        super().__init__(f"{key} at step {step}")
        self.key, self.step = key, step


class SuiteStopped(Exception):
    """The suite stopped on request; ``stopped`` names each cell in progress and its step."""

    def __init__(self, stopped: Sequence[str]) -> None:
        where = ", ".join(stopped) if stopped else "no cell was in progress"
        super().__init__(f"stopped on request: {where}; run the same command to resume")
        self.stopped = list(stopped)


def _summary(evals: list[dict[str, Any]]) -> dict[str, Any]:
    scores = [(e["step"], e["metrics"]["normalized_score"]) for e in evals if e["kind"] == "returns"]
    values = [e for e in evals if e["kind"] == "value"]
    noisy = [e for e in evals if e["kind"] == "noisy"]
    out: dict[str, Any] = {}
    if scores:
        last10 = [s for _, s in scores[-10:]]
        out.update(
            final_score=scores[-1][1],
            final10_mean=float(np.mean(last10)),
            best_score=max(s for _, s in scores),
            best_step=max(scores, key=lambda t: t[1])[0],
        )
    if values:
        out.update(
            value_abs_error_mean=float(np.mean([v["metrics"]["value_abs_error_mean"] for v in values[-10:]])),
            value_error_final=values[-1]["metrics"]["value_error_mean"],
        )
    for sigma in sorted({e["noise_sigma"] for e in noisy}):
        last = [e["metrics"]["normalized_score"] for e in noisy if e["noise_sigma"] == sigma][-10:]
        out[f"noisy_final10_mean_sigma{sigma:g}"] = float(np.mean(last))
    return out


def _finish_cell(
    cell: Cell,
    out: Path,
    result: Any,
    dataset_size: int,
    start: float,
    record_trajectories: bool,
    cell_seconds: float | None = None,
    share: int = 1,
    cpu_seconds: float | None = None,
    runs: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Summarize a trained cell into ``result.json`` (written last: its presence marks the cell done).

    ``cell_seconds`` and ``cpu_seconds``: the cell's wall and CPU time over all its resumes
    (``CellClock``); ``share``: how many cells trained together in this process (stacked seeds
    split its core-hours and CPU time); ``runs``: the processes that trained it (``CellClock``),
    each with the step it started from and its commit. ``commit`` is the last run's."""
    evals = [json.loads(x) for x in (out / "evals.jsonl").read_text().splitlines() if x.strip()]
    cfg = cell.train_config()
    wall = time.time() - start
    seconds = cell_seconds if cell_seconds is not None else wall
    summary = {
        "suite": cell.suite,
        "arm": cell.arm.label,
        "algo": cell.arm.algo,
        "task": cell.task,
        "seed": cell.seed,
        "steps": result.final_step,
        "profile": cell.profile.name,
        "overrides": dict(cell.arm.overrides),
        "dataset_size": dataset_size,
        "wall_seconds": wall,
        "cell_seconds": seconds,
        "threads": cfg.threads,
        "core_hours": seconds * cfg.threads / share / 3600,
        "cpu_hours": None if cpu_seconds is None else cpu_seconds / share / 3600,
        "commit": code_commit(),
        **({"runs": runs} if runs is not None else {}),
        **_summary(evals),
    }
    if record_trajectories and result.checkpoint is not None:
        traj = collect_trajectories(out, result.final_step)
        if not traj["goals"]:  # a run without the recorder: its final checkpoint's episodes
            traj = maze_trajectories(result.checkpoint, cell.seed)
        traj["source"] = (
            "policy at each log step of the last 10% of training" if "steps" in traj else "final checkpoint"
        )
        (out / "trajectories.json").write_text(json.dumps(traj))
        summary["goal_shares"] = {str(g): traj["goals"].count(g) / len(traj["goals"]) for g in (-1, 0, 1, 2)}
    with atomic_path(out / "result.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2))
    return summary


def run_cell(
    cell: Cell,
    out: Path,
    data_dir: Path | None,
    record_trajectories: bool,
    progress: bool = False,
    stop_event: Any = None,
) -> dict[str, Any]:
    """Train ``cell`` to its end under ``out`` and summarize it; ``CellStopped`` if
    ``stop_event`` is set first (the cell is checkpointed at the step it reached)."""
    from a2pr_core.data import load_dataset
    from a2pr_core.training import Trainer

    code_commit()
    cfg = cell.train_config()
    start = time.time()
    dataset = load_dataset(cfg.dataset_name, data_dir=data_dir, size=cell.profile.dataset_size)
    clock = CellClock(out)
    callbacks: list[TrainingCallbacksBase] = [clock]
    recorder = TrajectoryRecorder(out, cell, cfg.eval_episodes) if record_trajectories else None
    if recorder is not None:
        callbacks.append(recorder)
    trainer = Trainer(cfg, dataset, out, callbacks=callbacks, progress=progress)
    clock.begin(trainer.step, code_commit())
    if recorder is not None:
        recorder.trainer = trainer
    result = trainer.run(stop_event)
    if result.stopped:
        raise CellStopped(cell.key, result.final_step)
    return _finish_cell(
        cell,
        out,
        result,
        len(dataset),
        start,
        record_trajectories,
        cell_seconds=clock.seconds(),
        cpu_seconds=clock.cpu_seconds(),
        runs=clock.runs,
    )


def run_stacked(
    cells: Sequence[Cell],
    outs: Sequence[Path],
    data_dir: Path | None,
    record_trajectories: bool,
    stop_event: Any = None,
) -> list[dict[str, Any]]:
    """Cells that differ only in their seed, trained together (``MultiSeedTrainer``: stacked
    parameters, each seed exactly its single-seed run up to float rounding). Seeds that would
    resume from different steps are run one at a time instead."""
    from a2pr_core.data import load_dataset
    from a2pr_core.multiseed import MultiSeedTrainer

    code_commit()
    cfg = cells[0].train_config()
    start = time.time()
    dataset = load_dataset(cfg.dataset_name, data_dir=data_dir, size=cells[0].profile.dataset_size)
    start_cpu = time.process_time()
    try:
        trainer = MultiSeedTrainer(cfg, [c.seed for c in cells], dataset, list(outs))
    except ValueError as exc:  # different resume points
        log.info("%s: %s; running the seeds one at a time", cells[0].key, exc)
        return [run_cell(c, o, data_dir, record_trajectories, stop_event=stop_event) for c, o in zip(cells, outs)]
    results = trainer.run(stop_event)
    if any(r.stopped for r in results):
        raise CellStopped(", ".join(c.key for c in cells), results[0].final_step)
    cpu = time.process_time() - start_cpu  # this process's run only (a resumed stack's earlier time is not in it)
    return [
        _finish_cell(c, o, r, len(dataset), start, record_trajectories, share=len(cells), cpu_seconds=cpu)
        for c, o, r in zip(cells, outs, results)
    ]


def seed_groups(cells: Sequence[Cell]) -> list[list[Cell]]:
    """Cells grouped by everything but the seed (arm, task, steps), in first-seen order."""
    groups: dict[tuple[Any, ...], list[Cell]] = {}
    for c in cells:
        groups.setdefault((c.arm, c.task, c.steps, c.noise_sigmas), []).append(c)
    return list(groups.values())


def train_unit(
    unit: Sequence[Cell],
    outs: Sequence[Path],
    dests: Sequence[Path],
    data_dir: Path | None,
    record_trajectories: bool,
    stop_event: Any = None,
) -> bool:
    """Train one unit (a cell, or seeds stacked) and publish it, holding every work
    directory's ``cell_lock`` throughout. False when there was nothing to train: by the time
    the locks were held, another process had finished it (a finished work directory that is
    not published yet is published here). ``CellBusy`` when another process holds a cell."""
    with contextlib.ExitStack() as stack:
        for out in outs:
            stack.enter_context(cell_lock(out))
        for out, dest in zip(outs, dests):
            if is_done(out) and not is_done(dest):
                publish_cell(out, dest)
        left = [(c, o, d) for c, o, d in zip(unit, outs, dests) if not is_done(d)]  # the others: done meanwhile
        if not left:
            return False
        if len(left) == 1:
            run_cell(left[0][0], left[0][1], data_dir, record_trajectories, stop_event=stop_event)
        else:
            run_stacked([c for c, _, _ in left], [o for _, o, _ in left], data_dir, record_trajectories, stop_event)
        for _, out, dest in left:
            publish_cell(out, dest)
    return True


def _cell_from_dict(d: dict[str, Any]) -> Cell:
    from a2pr_core.experiments.suites import Arm

    arm = Arm(**{**d["arm"], "overrides": tuple(tuple(x) for x in d["arm"]["overrides"])})
    prof = d["profile"]
    return Cell(
        d["suite"],
        arm,
        d["task"],
        d["seed"],
        d["steps"],
        Profile(
            **{
                **prof,
                "seeds": tuple(prof["seeds"]),
                "suites": tuple(prof["suites"]) if prof.get("suites") is not None else None,
            }
        ),
        tuple(d["noise_sigmas"]),
    )


_WORKER_STOP: Any = None
"""A pool worker's stop event (the parent's multiprocessing Event), set by ``_init_worker``."""


def _init_worker(stop: Any) -> None:
    global _WORKER_STOP
    _WORKER_STOP = stop
    # A Ctrl-C reaches the whole process group: the parent turns it into ``stop`` for everyone.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _run_job(
    args: tuple[list[dict[str, Any]], list[str], list[str], str | None, bool],
) -> tuple[bool, str | None, str | None]:
    """A worker process's job: one cell, or a group of seeds trained stacked (``train_unit``).
    Returns (trained and published, where it stopped after a stop request, why it was
    skipped: another process holds it). Nothing starts after a stop request."""
    cell_dicts, outs, dests, data_dir, record = args
    from a2pr_core.threads import configure_threads

    if _WORKER_STOP is not None and _WORKER_STOP.is_set():
        return False, None, None
    configure_threads(1)
    cells = [_cell_from_dict(d) for d in cell_dicts]
    data = Path(data_dir) if data_dir else None
    try:
        trained = train_unit(cells, [Path(o) for o in outs], [Path(d) for d in dests], data, record, _WORKER_STOP)
        return trained, None, None
    except CellStopped as exc:
        return False, str(exc), None
    except CellBusy as exc:
        return False, None, str(exc)


def run_suite(
    suite: Suite,
    profile: Profile,
    root: Path,
    data_dir: Path | None = None,
    jobs: int = 1,
    on_done: Callable[[Cell, dict[str, Any]], None] | None = None,
    cells: Sequence[Cell] | None = None,
    stack_seeds: bool = False,
    results_root: Path | None = None,
    stop_event: threading.Event | None = None,
) -> list[dict[str, Any]]:
    """Run every unfinished cell (``jobs`` processes, one torch thread each) and return all
    results. ``root``: the work tree (run directories, checkpoints). ``results_root``: the
    results tree (default ``results/`` of the repository); a cell with ``result.json`` there
    is finished and skipped, and each cell that finishes is published there at once (before
    ``on_done`` sees it). ``stack_seeds``: the unfinished seeds of each arm x task train
    together in one process (``MultiSeedTrainer``; not for suites that record trajectories).
    ``stop_event``: once set, every cell in progress checkpoints at the step it reached, no
    other cell starts, and ``SuiteStopped`` names where each stopped (cells finished before
    are published as usual)."""
    from a2pr_core.data import load_dataset

    results_root = Path(results_root) if results_root is not None else RESULTS_ROOT
    cells = list(cells if cells is not None else suite.cells(profile))

    def work(c: Cell) -> Path:
        return cell_dir(root, suite, profile, c)

    def dest(c: Cell) -> Path:
        return result_dir(results_root, suite, profile, c)

    for c in cells:
        for path in (dest(c), work(c)):
            check_same_length(path, c)
        if not is_done(dest(c)) and is_done(work(c)):  # finished but not published (interrupted in between)
            with contextlib.suppress(CellBusy), cell_lock(work(c)):  # busy: its holder publishes it
                publish_cell(work(c), dest(c))
    todo = [c for c in cells if not is_done(dest(c))]
    # Make each dataset once, before any worker needs it.
    for task in sorted({c.task for c in todo}):
        load_dataset(task, data_dir=data_dir, size=profile.dataset_size)
    stack = stack_seeds and not suite.record_trajectories
    log.info(
        "suite %s (%s): %d cells, %d to run%s",
        suite.name,
        profile.name,
        len(cells),
        len(todo),
        " (seeds stacked)" if stack else "",
    )
    units = seed_groups(todo) if stack else [[c] for c in todo]

    def finished(unit: list[Cell]) -> None:
        for c in unit:
            if on_done:
                on_done(c, json.loads((dest(c) / "result.json").read_text()))

    stopped: list[str] = []
    if jobs <= 1:
        for unit in units:
            if stop_event is not None and stop_event.is_set():
                break
            try:
                trained = train_unit(
                    unit,
                    [work(c) for c in unit],
                    [dest(c) for c in unit],
                    data_dir,
                    suite.record_trajectories,
                    stop_event=stop_event,
                )
            except CellStopped as exc:
                stopped.append(str(exc))
                break
            except CellBusy as exc:
                log.info("%s; skipped", exc)
                continue
            if trained:
                finished(unit)
    else:
        args = [
            (
                [asdict(c) for c in unit],
                [str(work(c)) for c in unit],
                [str(dest(c)) for c in unit],
                str(data_dir) if data_dir else None,
                suite.record_trajectories,
            )
            for unit in units
        ]
        ctx = mp.get_context("spawn")
        worker_stop = ctx.Event()
        pool_done = threading.Event()

        def relay(caller_stop: threading.Event) -> None:  # the caller's (thread) event to the workers' one
            while not pool_done.is_set():
                if caller_stop.wait(0.2):
                    worker_stop.set()
                    return

        relay_thread = None
        if stop_event is not None:
            relay_thread = threading.Thread(target=relay, args=(stop_event,), name="suite-stop-relay", daemon=True)
            relay_thread.start()
        try:
            with ctx.Pool(jobs, initializer=_init_worker, initargs=(worker_stop,)) as pool:
                for unit, (trained, where, busy) in zip(units, pool.imap(_run_job, args)):
                    if where is not None:
                        stopped.append(where)
                    elif busy is not None:
                        log.info("%s; skipped", busy)
                    elif trained:
                        finished(unit)
        finally:
            pool_done.set()
            if relay_thread is not None:
                relay_thread.join()
    if stop_event is not None and stop_event.is_set():
        raise SuiteStopped(stopped)
    return [json.loads((dest(c) / "result.json").read_text()) for c in cells if is_done(dest(c))]
