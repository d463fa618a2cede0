"""The compute ledger of a profile: every cell's estimated core-hours, from measured rates.

A cell runs in one process on one torch thread, so its cost in core-hours is its wall time.
The estimate is computed, never typed: training takes ``steps / steps_per_s`` of the arm's
algorithm (an ``a2pr bench train`` JSON, ``algorithms.<case>.steps_per_s``), and the in-process
evaluations take their environment steps over the measured policy-in-the-loop rate (an
``a2pr bench eval`` JSON, ``actor_in_process.env_steps_per_s``), each episode counted at the
environment's step limit (an upper bound: a locomotion episode that falls ends early). Given
several rate files, the slowest measurement of each rate is used.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from a2pr_core.experiments.suites import (
    BUDGET_STAGES,
    SUITES,
    BudgetStage,
    BudgetUnit,
    Cell,
    Profile,
    Suite,
    profile_suites,
)

REPO = Path(__file__).resolve().parents[2]
# One thread on the 2-core machine: idle (docs/performance.md) and shared with ~7 engineers'
# work (2026-12-15); the slower of each rate counts.
DEFAULT_RATE_FILES: tuple[Path, ...] = (
    REPO / "docs" / "bench" / "idle_2026-12-13_train_threads1.json",
    REPO / "docs" / "bench" / "shared_2026-12-15_train_threads1.json",
    REPO / "docs" / "bench" / "idle_2026-12-13_eval.json",
)
BUDGET_CORE_HOURS = 30.0  # a profile's allowance where it has no stages (BUDGET_STAGES)
CELL_LIMIT_MINUTES = 90.0
# Each algorithm's `a2pr bench train` case (the official variant is a2pr's default).
ALGO_CASES: dict[str, str] = {"a2pr": "a2pr-official", "td3bc": "td3bc", "iql": "iql"}
# Recorded maze trajectories (runner.TRAJECTORY_*) are counted like evaluation episodes.


@dataclass(frozen=True)
class Rates:
    train_steps_per_s: dict[str, float]  # bench case -> steps/s
    env_steps_per_s: float
    sources: tuple[str, ...]


def load_rates(paths: Sequence[Path] = DEFAULT_RATE_FILES) -> Rates:
    """The slowest of each rate over ``paths`` (bench train and bench eval JSON files)."""
    train: dict[str, float] = {}
    env: list[float] = []
    for path in paths:
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"rates: cannot read {path}: {exc}") from exc
        for case, rec in (data.get("algorithms") or {}).items():
            rate = float(rec["steps_per_s"])
            train[case] = min(rate, train.get(case, math.inf))
        if "actor_in_process" in data:
            env.append(float(data["actor_in_process"]["env_steps_per_s"]))
        if "algorithms" not in data and "actor_in_process" not in data:
            raise ValueError(
                f"rates: {path} is neither an `a2pr bench train` nor an `a2pr bench eval` JSON "
                "(no 'algorithms' or 'actor_in_process' key)"
            )
    if not env:
        raise ValueError(f"rates: no `a2pr bench eval` JSON among {[str(p) for p in paths]}")
    return Rates(train, min(env), tuple(_shown(Path(p)) for p in paths))


def _shown(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def max_episode_steps(task: str) -> int:
    """The task's episode step limit: the registered TimeLimit, else the env's own (the maze
    truncates itself)."""
    import gymnasium as gym

    from a2pr_core.envs.tasks import make_env, parse_task

    env_id = parse_task(task).env_id
    if env_id.startswith("a2pr/"):
        import a2pr_core.envs.registration  # noqa: F401  (a2pr/* ids)
    limit = gym.spec(env_id).max_episode_steps
    if not limit:
        env = make_env(env_id)
        limit = getattr(env.unwrapped, "max_episode_steps", None)
        env.close()
    if not limit:
        raise ValueError(f"task: {task!r} has no step limit to bound its episodes by")
    return int(limit)


_LIMITS: dict[str, int] = {}


def _limit(task: str) -> int:
    if task not in _LIMITS:
        _LIMITS[task] = max_episode_steps(task)
    return _LIMITS[task]


def cell_seconds(suite: Suite, cell: Cell, rates: Rates) -> dict[str, float]:
    """Estimated wall seconds of one cell on one thread: training and evaluation."""
    from a2pr_core.experiments.cell_records import trajectory_steps

    case = ALGO_CASES.get(cell.arm.algo)
    if case is None or case not in rates.train_steps_per_s:
        raise ValueError(
            f"arm {cell.arm.label!r}: no measured steps/s for algo {cell.arm.algo!r} "
            f"(bench case {case!r}) in {list(rates.sources)}"
        )
    train = cell.steps / rates.train_steps_per_s[case]
    cfg = cell.train_config()
    evals = math.ceil(cell.steps / cfg.eval_every) if cfg.eval_every else 1
    episodes = cfg.eval_episodes * (1 + sum(1 for s in cfg.noise_sigmas if s > 0)) + cfg.mc_states
    if suite.record_trajectories:
        episodes_extra = len(trajectory_steps(cell.steps)) * cfg.eval_episodes
    else:
        episodes_extra = 0
    env_steps = (evals * episodes + episodes_extra) * _limit(cell.task)
    return {"train": train, "eval": env_steps / rates.env_steps_per_s}


def suite_ledger(suite: Suite, profile: Profile, rates: Rates) -> dict[str, Any]:
    return _ledger(suite.name, suite, suite.cells(profile), rates)


def unit_cells(unit: BudgetUnit, profile: Profile) -> list[Cell]:
    suite = SUITES[unit.suite]
    return [c for c in suite.cells(profile, unit.tasks) if unit.arms is None or c.arm.label in unit.arms]


def unit_ledger(unit: BudgetUnit, profile: Profile, rates: Rates) -> dict[str, Any]:
    return _ledger(unit.name, SUITES[unit.suite], unit_cells(unit, profile), rates)


def _ledger(name: str, suite: Suite, cells: Sequence[Cell], rates: Rates) -> dict[str, Any]:
    per = [cell_seconds(suite, c, rates) for c in cells]
    total = [p["train"] + p["eval"] for p in per]
    return {
        "suite": name,
        "cells": len(cells),
        "tasks": list(dict.fromkeys(c.task for c in cells)),
        "arms": list(dict.fromkeys(c.arm.label for c in cells)),
        "steps": sorted({c.steps for c in cells}),
        "core_hours": sum(total) / 3600,
        "train_core_hours": sum(p["train"] for p in per) / 3600,
        "eval_core_hours": sum(p["eval"] for p in per) / 3600,
        "longest_cell_minutes": max(total) / 60 if total else 0.0,
    }


def _rates_json(rates: Rates) -> dict[str, Any]:
    return {
        "train_steps_per_s": rates.train_steps_per_s,
        "env_steps_per_s": rates.env_steps_per_s,
        "sources": list(rates.sources),
    }


def plan(profile: Profile, rates: Rates, suites: Sequence[str] | None = None) -> dict[str, Any]:
    """The ledger of ``suites`` (default: the profile's) and whether it fits the budget."""
    names = list(suites) if suites is not None else profile_suites(profile)
    rows, unpriced = [], []
    for n in names:
        try:
            rows.append(suite_ledger(SUITES[n], profile, rates))
        except ValueError as exc:  # an arm without a measured rate
            unpriced.append({"suite": n, "reason": str(exc)})
    total = sum(r["core_hours"] for r in rows)
    longest = max((r["longest_cell_minutes"] for r in rows), default=0.0)
    return {
        "profile": profile.name,
        "suites": rows,
        "unpriced": unpriced,
        "core_hours": total,
        "longest_cell_minutes": longest,
        "budget_core_hours": BUDGET_CORE_HOURS,
        "cell_limit_minutes": CELL_LIMIT_MINUTES,
        "fits": not unpriced and total <= BUDGET_CORE_HOURS and longest <= CELL_LIMIT_MINUTES,
        "rates": _rates_json(rates),
    }


def recorded_hours(result: dict[str, Any]) -> tuple[float, float | None]:
    """A finished cell's core-hours (wall x threads) and CPU hours as its ``result.json`` has
    them (CPU hours: None for a cell that did not record them)."""
    core = float(result.get("core_hours", result.get("wall_seconds", 0.0) / 3600))
    cpu = result.get("cpu_hours")
    return core, None if cpu is None else float(cpu)


def progress(
    profile: Profile,
    rates: Rates,
    results_root: Path,
    suites: Sequence[str] | None = None,
    work_root: Path | None = None,
) -> list[dict[str, Any]]:
    """Per suite, how far the results tree is: cells finished, the core-hours they recorded
    (and CPU hours, over the cells that recorded them) and the estimate for the cells left.
    With ``work_root`` (``a2pr suite run --root``), an unfinished cell with a checkpoint there, or
    one a process trains now, is in progress: it is listed with that checkpoint's step and the
    pid of the process training it (None: stopped), and only its steps after the checkpoint
    count in the estimate."""
    from a2pr_core.checkpoint import list_checkpoints
    from a2pr_core.experiments.results_tree import cell_dir, is_done, lock_holder, result_dir

    rows = []
    for name in list(suites) if suites is not None else profile_suites(profile):
        suite = SUITES[name]
        cells = suite.cells(profile)
        core = cpu = left = 0.0
        done = cpu_cells = 0
        running: list[dict[str, Any]] = []
        for cell in cells:
            path = result_dir(results_root, suite, profile, cell)
            if is_done(path):
                done += 1
                c, u = recorded_hours(json.loads((path / "result.json").read_text()))
                core += c
                if u is not None:
                    cpu += u
                    cpu_cells += 1
            else:
                est = cell_seconds(suite, cell, rates)
                work = cell_dir(work_root, suite, profile, cell) if work_root else None
                ckpts = list_checkpoints(work / "checkpoints") if work else []
                step = min(ckpts[-1][0], cell.steps) if ckpts else 0
                pid = lock_holder(work) if work else None
                if step or pid:
                    running.append(
                        {"cell": cell.key, "step": step, "steps": cell.steps, "pid": pid, **_last_logged(work)}
                    )
                left += (est["train"] + est["eval"]) * (1 - step / cell.steps) / 3600
        rows.append(
            {
                "suite": name,
                "cells": len(cells),
                "done": done,
                "spent_core_hours": core,
                "spent_cpu_hours": cpu,
                "cells_with_cpu_hours": cpu_cells,
                "left_core_hours": left,
                "in_progress": running,
            }
        )
    return rows


def _last_logged(work: Path | None) -> dict[str, Any]:
    """The last step the cell's ``metrics.jsonl`` logged and its training speed there, as
    ``logged_step`` and ``steps_per_second``; empty when the work tree has no such line. A line
    being written (no newline yet, or not JSON) is skipped, not an error."""
    path = work / "metrics.jsonl" if work else None
    if path is None or not path.is_file():
        return {}
    with path.open("rb") as f:
        f.seek(max(0, f.seek(0, os.SEEK_END) - 8192))
        tail = f.read().decode("utf-8", "replace").split("\n")
    for line in reversed(tail[:-1]):  # the text after the last newline may be half written
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and isinstance(row.get("step"), int):
            sps = row.get("steps_per_second")
            return {"logged_step": row["step"], **({"steps_per_second": float(sps)} if sps else {})}
    return {}


def format_progress(rows: Sequence[dict[str, Any]], results_root: Path) -> str:
    lines = [
        f"progress in {results_root}: finished cells, what they recorded, the estimate for the rest",
        f"{'suite':12s} {'done':>7s} {'spent core-h':>13s} {'cpu-h':>14s} {'left core-h (est.)':>19s}",
    ]
    for r in rows:
        cpu = f"{r['spent_cpu_hours']:.2f} ({r['cells_with_cpu_hours']} cells)" if r["cells_with_cpu_hours"] else "-"
        lines.append(
            f"{r['suite']:12s} {r['done']:3d}/{r['cells']:<3d} {r['spent_core_hours']:13.2f} {cpu:>14s} "
            f"{r['left_core_hours']:19.2f}"
        )
    lines.append(
        f"{'total':12s} {sum(r['done'] for r in rows):3d}/{sum(r['cells'] for r in rows):<3d} "
        f"{sum(r['spent_core_hours'] for r in rows):13.2f} {'':>14s} {sum(r['left_core_hours'] for r in rows):19.2f}"
    )
    for r in rows:
        for c in r.get("in_progress", []):
            now = f"training now (pid {c['pid']})" if c.get("pid") else "stopped"
            sps, logged = c.get("steps_per_second"), c.get("logged_step")
            if c.get("pid") and sps and logged is not None:
                left_min = max(0, c["steps"] - logged) / sps / 60
                now += f", logged step {logged} at {sps:.1f} steps/s: ~{left_min:.0f} min of training left at that rate"
            lines.append(
                f"in progress: {r['suite']} {c['cell']}, checkpoint at step {c['step']} of {c['steps']}, {now}"
            )
    return "\n".join(lines)


def stage_plan(
    stage: BudgetStage,
    profile: Profile,
    rates: Rates,
    core_hours: float | None = None,
    cell_limit_minutes: float = CELL_LIMIT_MINUTES,
) -> dict[str, Any]:
    """The ledger of one budget stage: the longest prefix of its units that fits its allowance
    (``core_hours``, default the stage's) with no cell over the limit, and the units dropped
    after it, each priced as if it ran."""
    limit = stage.core_hours if core_hours is None else core_hours
    rows = [unit_ledger(u, profile, rates) for u in stage.units]
    chosen: list[dict[str, Any]] = []
    total = 0.0
    for row in rows:
        if total + row["core_hours"] > limit or row["longest_cell_minutes"] > cell_limit_minutes:
            break
        chosen.append(row)
        total += row["core_hours"]
    return {
        "profile": profile.name,
        "stage": stage.name,
        "suites": chosen,
        "dropped": rows[len(chosen) :],
        "unpriced": [],
        "core_hours": total,
        "longest_cell_minutes": max((r["longest_cell_minutes"] for r in chosen), default=0.0),
        "budget_core_hours": limit,
        "cell_limit_minutes": cell_limit_minutes,
        "fits": total <= limit,
        "rates": _rates_json(rates),
    }


def chosen_units(profile: Profile, rates: Rates) -> list[BudgetUnit]:
    """Every stage's units that fit, in stage order: what the budget profile runs."""
    out: list[BudgetUnit] = []
    for stage in BUDGET_STAGES:
        n = len(stage_plan(stage, profile, rates)["suites"])
        out += stage.units[:n]
    return out


def format_plan(p: dict[str, Any], dropped: Sequence[dict[str, Any]] = ()) -> str:
    head = f"stage {p['stage']!r} of " if p.get("stage") else ""
    lines = [
        f"{head}profile {p['profile']}: estimated core-hours per suite (one cell = one process, one thread)",
        f"{'suite':24s} {'cells':>5s} {'steps':>9s} {'train h':>8s} {'eval h':>7s} {'core-h':>7s} "
        f"{'longest cell':>13s}",
    ]
    for r in p["suites"]:
        lines.append(
            f"{r['suite']:24s} {r['cells']:5d} {','.join(map(str, r['steps'])):>9s} {r['train_core_hours']:8.2f} "
            f"{r['eval_core_hours']:7.2f} {r['core_hours']:7.2f} {r['longest_cell_minutes']:9.1f} min"
        )
    lines.append(
        f"{'total':24s} {sum(r['cells'] for r in p['suites']):5d} {'':9s} {'':8s} {'':7s} {p['core_hours']:7.2f} "
        f"{p['longest_cell_minutes']:9.1f} min"
    )
    whose = "the stage's" if p.get("stage") else "the budget profile's"
    lines.append(
        f"limits ({whose}): {p['budget_core_hours']:g} core-hours, "
        f"{p['cell_limit_minutes']:g} min per cell: " + ("fits" if p["fits"] else "DOES NOT FIT")
    )
    for r in p.get("unpriced", []):
        lines.append(f"not priced {r['suite']}: {r['reason']}")
    for r in dropped:
        lines.append(
            f"dropped {r['suite']}: {r['core_hours']:.2f} core-hours, longest cell {r['longest_cell_minutes']:.1f} min "
            f"(would not fit after the suites above)"
        )
    rates = p["rates"]
    lines.append(
        "rates: "
        + ", ".join(f"{k} {v:.1f} steps/s" for k, v in sorted(rates["train_steps_per_s"].items()))
        + f", evaluation {rates['env_steps_per_s']:.0f} env steps/s; from "
        + ", ".join(rates["sources"])
    )
    return "\n".join(lines)
