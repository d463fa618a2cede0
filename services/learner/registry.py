"""The run registry: one SQLite file under the learner's root directory.

Tables: ``runs`` (one row per run: state, spec, resolved configs, progress, newest checkpoint),
``evaluations`` (results keyed ``(run_id, step, kind, sigma)``: a second report of the same key
is a duplicate and changes nothing) and ``skipped`` (checkpoints an evaluator passed over).
Every update is one transaction; the database runs in WAL mode, so a crash leaves the last
committed state. Opening the registry marks runs that were PENDING or RUNNING (the previous
learner died under them) as INTERRUPTED, so the server can resume them.

A write the storage refuses (a full disk, an I/O error, a read-only or locked file) raises
``StorageError`` with SQLite's first error and the file's path: SQLite may already have rolled
the transaction back itself (it does on a full disk), so a failing ROLLBACK never replaces it.
"""

from __future__ import annotations

import builtins  # builtins.list: in the class, after its method list(), "list" names that method
import errno
import json
import logging
import sqlite3
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from services.records import EvalResult, RunInfo, RunState, TrainingSpec

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1

# Errors that mean the storage has no room: SQLite's SQLITE_FULL, and the OS's.
_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})


class StorageError(Exception):
    """The storage refused a read or write of ``path``; ``full`` when it has no room left
    (a full disk or quota), else an I/O error, a read-only or a locked file."""

    def __init__(self, path: Path, cause: BaseException, action: str = "write") -> None:
        self.path = Path(path)
        self.full = is_storage_full(cause)
        what = "the disk is full" if self.full else "storage unavailable"
        super().__init__(f"{what}: cannot {action} {self.path} ({cause})")


def is_storage_full(exc: BaseException) -> bool:
    """Whether ``exc`` says the storage has no room: SQLite's "database or disk is full"
    (SQLITE_FULL), or an OSError ENOSPC, EDQUOT or EFBIG."""
    if isinstance(exc, OSError):
        return exc.errno in _FULL_ERRNOS
    code = getattr(exc, "sqlite_errorcode", None)  # Python >= 3.11
    if code is not None:
        return (code & 0xFF) == sqlite3.SQLITE_FULL
    return "database or disk is full" in str(exc)


_SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    run_id TEXT PRIMARY KEY,
    state TEXT NOT NULL,
    spec_json TEXT NOT NULL,
    train_config_json TEXT NOT NULL,
    algo_config_json TEXT NOT NULL,
    created_at REAL NOT NULL,
    updated_at REAL NOT NULL,
    step INTEGER NOT NULL DEFAULT 0,
    total_steps INTEGER NOT NULL,
    last_checkpoint_step INTEGER NOT NULL DEFAULT -1,
    error TEXT NOT NULL DEFAULT '',
    steps_per_second REAL NOT NULL DEFAULT 0,
    latest_metrics_json TEXT NOT NULL DEFAULT '{}'
);
CREATE INDEX IF NOT EXISTS runs_by_created ON runs (created_at DESC, run_id DESC);
CREATE TABLE IF NOT EXISTS evaluations (
    run_id TEXT NOT NULL REFERENCES runs (run_id),
    step INTEGER NOT NULL,
    kind TEXT NOT NULL,
    sigma REAL NOT NULL,
    result_json TEXT NOT NULL,
    recorded_at REAL NOT NULL,
    PRIMARY KEY (run_id, step, kind, sigma)
);
CREATE TABLE IF NOT EXISTS skipped (
    run_id TEXT NOT NULL REFERENCES runs (run_id),
    step INTEGER NOT NULL,
    recorded_at REAL NOT NULL,
    PRIMARY KEY (run_id, step)
);
"""


class RunRegistry:
    """Thread-safe access to the registry file (one connection, one lock)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._conn = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None)
        self._conn.row_factory = sqlite3.Row
        with self._lock:
            self._conn.execute("PRAGMA journal_mode=WAL")
            self._conn.execute("PRAGMA synchronous=FULL")
            self._conn.execute("PRAGMA foreign_keys=ON")
            self._conn.executescript(_SCHEMA)
            self._conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
        self.interrupted = self._mark_interrupted()

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    # ------------------------------------------------------------------------------ writes

    def _write(self, sql: str, params: Sequence[Any]) -> int:
        """One statement in one transaction; a failure raises its first error (StorageError
        for an operational one: a full disk, I/O, locking), never the ROLLBACK's."""
        with self._lock:
            try:
                self._conn.execute("BEGIN IMMEDIATE")
                try:
                    cur = self._conn.execute(sql, params)
                    self._conn.execute("COMMIT")
                except BaseException as first:
                    self._rollback(first)
                    raise
            except sqlite3.OperationalError as exc:
                raise StorageError(self.path, exc) from exc
            return cur.rowcount

    def _rollback(self, first: BaseException) -> None:
        """Roll back after ``first``, unless SQLite already did (it does on SQLITE_FULL and some
        I/O errors); a ROLLBACK that fails too is logged, and ``first`` is what the caller sees."""
        if not self._conn.in_transaction:
            return
        try:
            self._conn.execute("ROLLBACK")
        except sqlite3.Error as exc:
            log.warning("registry %s: ROLLBACK after %r failed too: %s", self.path, first, exc)

    def _mark_interrupted(self) -> list[str]:
        with self._lock:
            rows = self._conn.execute(
                "SELECT run_id FROM runs WHERE state IN (?, ?)",
                (RunState.PENDING.value, RunState.RUNNING.value),
            ).fetchall()
        ids = [r["run_id"] for r in rows]
        for run_id in ids:
            self.set_state(run_id, RunState.INTERRUPTED)
        # A run that was asked to stop stays stopped (never resumed), whatever its last checkpoint.
        self._write(
            "UPDATE runs SET state = ?, updated_at = ? WHERE state = ?",
            (RunState.STOPPED.value, time.time(), RunState.STOPPING.value),
        )
        return ids

    def create_run(
        self,
        run_id: str,
        spec: TrainingSpec,
        train_config: Mapping[str, Any],
        algo_config: Mapping[str, Any],
        total_steps: int,
    ) -> RunInfo:
        now = time.time()
        self._write(
            "INSERT INTO runs (run_id, state, spec_json, train_config_json, algo_config_json,"
            " created_at, updated_at, total_steps) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            (
                run_id,
                RunState.PENDING.value,
                json.dumps(spec.to_dict()),
                json.dumps(dict(train_config)),
                json.dumps(dict(algo_config)),
                now,
                now,
                total_steps,
            ),
        )
        return self.get(run_id)  # type: ignore[return-value]  # the run was just inserted

    def set_state(self, run_id: str, state: RunState, error: str = "") -> None:
        self._write(
            "UPDATE runs SET state = ?, error = ?, updated_at = ? WHERE run_id = ?",
            (state.value, error, time.time(), run_id),
        )

    def update_progress(self, run_id: str, step: int, steps_per_second: float, metrics: Mapping[str, float]) -> None:
        """The run's latest metrics; its step is the furthest reached (a resumed run trains the
        steps after its checkpoint again, and its step never goes back)."""
        self._write(
            "UPDATE runs SET step = MAX(step, ?), steps_per_second = ?, latest_metrics_json = ?, updated_at = ?"
            " WHERE run_id = ?",
            (step, steps_per_second, json.dumps(dict(metrics)), time.time(), run_id),
        )

    def update_checkpoint(self, run_id: str, step: int) -> None:
        self._write(
            "UPDATE runs SET last_checkpoint_step = MAX(last_checkpoint_step, ?),"
            " step = MAX(step, ?), updated_at = ? WHERE run_id = ?",
            (step, step, time.time(), run_id),
        )

    def add_evaluation(self, run_id: str, result: EvalResult) -> bool:
        """Record a result; False if ``(run, step, kind, sigma)`` was already recorded."""
        step, kind, sigma = result.key
        n = self._write(
            "INSERT OR IGNORE INTO evaluations (run_id, step, kind, sigma, result_json, recorded_at)"
            " VALUES (?, ?, ?, ?, ?, ?)",
            (run_id, step, kind, sigma, json.dumps(result.to_dict()), time.time()),
        )
        return n > 0

    def add_skipped(self, run_id: str, steps: Iterable[int]) -> int:
        """Record checkpoints an evaluator skipped; returns how many were new."""
        new = 0
        for step in steps:
            new += self._write(
                "INSERT OR IGNORE INTO skipped (run_id, step, recorded_at) VALUES (?, ?, ?)",
                (run_id, int(step), time.time()),
            )
        return new

    # ------------------------------------------------------------------------------- reads

    def _query(self, sql: str, params: Sequence[Any] = ()) -> list[sqlite3.Row]:
        with self._lock:
            try:
                return self._conn.execute(sql, params).fetchall()
            except sqlite3.OperationalError as exc:  # an I/O error or a locked file
                raise StorageError(self.path, exc, "read") from exc

    def get(self, run_id: str) -> RunInfo | None:
        rows = self._query("SELECT * FROM runs WHERE run_id = ?", (run_id,))
        return self._run_from_row(rows[0]) if rows else None

    def list(self, states: Sequence[RunState] = (), limit: int = 100, offset: int = 0) -> tuple[list[RunInfo], bool]:
        """Runs newest first; returns the page and whether more runs follow it."""
        where = ""
        params: list[Any] = []
        if states:
            where = f"WHERE state IN ({', '.join('?' for _ in states)})"
            params = [s.value for s in states]
        rows = self._query(
            f"SELECT * FROM runs {where} ORDER BY created_at DESC, run_id DESC LIMIT ? OFFSET ?",
            [*params, limit + 1, offset],
        )
        runs = [self._run_from_row(r) for r in rows[:limit]]
        return runs, len(rows) > limit

    def evaluations(self, run_id: str) -> builtins.list[EvalResult]:
        """Every recorded result of a run, in (step, kind, sigma) order."""
        return self.evaluations_page(run_id, limit=-1)[0]

    def evaluations_page(
        self, run_id: str, from_step: int = 0, limit: int = 100, offset: int = 0
    ) -> tuple[builtins.list[EvalResult], bool]:
        """Results with step >= from_step in (step, kind, sigma) order (``limit`` -1: all);
        returns the page and whether more follow it."""
        rows = self._query(
            "SELECT result_json FROM evaluations WHERE run_id = ? AND step >= ? ORDER BY step, kind, sigma"
            " LIMIT ? OFFSET ?",
            (run_id, from_step, -1 if limit < 0 else limit + 1, offset),
        )
        more = limit >= 0 and len(rows) > limit
        return [EvalResult.from_dict(json.loads(r["result_json"])) for r in (rows[:limit] if more else rows)], more

    def has_outcome(self, run_id: str, step: int) -> bool:
        """Whether a result, or a skip, is recorded for the run's checkpoint ``step``."""
        rows = self._query(
            "SELECT 1 FROM evaluations WHERE run_id = ? AND step = ?"
            " UNION ALL SELECT 1 FROM skipped WHERE run_id = ? AND step = ? LIMIT 1",
            (run_id, step, run_id, step),
        )
        return bool(rows)

    def skipped(self, run_id: str, from_step: int = 0) -> builtins.list[int]:
        rows = self._query("SELECT step FROM skipped WHERE run_id = ? AND step >= ? ORDER BY step", (run_id, from_step))
        return [int(r["step"]) for r in rows]

    def _latest_evaluations(self, run_id: str) -> tuple[EvalResult, ...]:
        rows = self._query(
            "SELECT e.result_json FROM evaluations e JOIN ("
            "  SELECT kind, sigma, MAX(step) AS step FROM evaluations WHERE run_id = ? GROUP BY kind, sigma"
            ") m ON e.kind = m.kind AND e.sigma = m.sigma AND e.step = m.step WHERE e.run_id = ?"
            " ORDER BY e.kind, e.sigma",
            (run_id, run_id),
        )
        return tuple(EvalResult.from_dict(json.loads(r["result_json"])) for r in rows)

    def _run_from_row(self, row: sqlite3.Row) -> RunInfo:
        return RunInfo(
            run_id=row["run_id"],
            state=RunState(row["state"]),
            spec=TrainingSpec.from_dict(json.loads(row["spec_json"])),
            step=int(row["step"]),
            total_steps=int(row["total_steps"]),
            last_checkpoint_step=int(row["last_checkpoint_step"]),
            created_at=float(row["created_at"]),
            updated_at=float(row["updated_at"]),
            error=row["error"],
            steps_per_second=float(row["steps_per_second"]),
            latest_metrics=json.loads(row["latest_metrics_json"]),
            latest_evaluations=self._latest_evaluations(row["run_id"]),
            train_config=json.loads(row["train_config_json"]),
            algo_config=json.loads(row["algo_config_json"]),
        )
