"""One run the evaluator follows: what the driver knows of it (``RunFollow``), its one-slot
mailbox (``Waiting``), the evaluation plan its checkpoints ask for, and the dataset states its
value estimates start from; with the learner API a follower uses and how its gRPC errors read.
``services.evaluator.driver`` follows the runs and hands these names on."""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from a2pr_core.evaluation import EvaluationPlan, evaluation_plan
from services.records import CheckpointBlob, EvalResult, RunInfo, RunState, sigma_key

# The driver's logger: the lines logged here are the driver's, and read as they did before.
log = logging.getLogger("services.evaluator.driver")


class LearnerAPI(Protocol):
    """What the driver needs of ``services.learner.client.LearnerClient``."""

    def list(self, states: Sequence[RunState] = ..., page_size: int = ...) -> list[RunInfo]: ...

    def watch(self, run_id: str, include_history: bool = ..., timeout: float | None = ...) -> Iterator[Any]: ...

    def stream_checkpoints(
        self,
        run_id: str,
        from_step: int = ...,
        existing_only: bool = ...,
        latest_only: bool = ...,
        timeout: float | None = ...,
    ) -> Iterator[CheckpointBlob]: ...

    def report(
        self, run_id: str, results: Sequence[EvalResult] = ..., skipped_steps: Sequence[int] = ..., evaluator: str = ...
    ) -> tuple[int, int]: ...

    def close(self) -> None: ...


def grpc_code(exc: BaseException) -> str:
    code = getattr(exc, "code", None)
    try:
        return str(code().name) if callable(code) else ""
    except Exception:
        return ""


def grpc_details(exc: BaseException) -> object:
    """A gRPC error's details, or the exception itself for any other error."""
    details = getattr(exc, "details", None)
    return details() if callable(details) else exc


def plan_from_meta(meta: dict[str, Any], step: int) -> EvaluationPlan:
    """The protocol's plan for the checkpoint at ``step``, from its resolved train config: the
    core's ``evaluation_plan``, the one the learner's inline evaluation follows too."""
    return evaluation_plan(meta.get("train_config", {}), step)


def plan_keys(plan: EvaluationPlan) -> list[tuple[str, float]]:
    """(kind name, sigma key) of each result ``plan`` asks for."""
    return [(kind.value, sigma_key(kind, sigma)) for kind, sigma in plan.kinds()]


@dataclass
class Waiting:
    """A checkpoint waiting in a run's mailbox."""

    blob: CheckpointBlob
    meta: dict[str, Any]
    received_at: float


@dataclass
class RunFollow:
    """What the driver knows of one followed run."""

    run_id: str
    algorithm: str = ""
    task: str = ""
    # (step, kind, sigma_key) the learner has recorded.
    recorded: set[tuple[int, str, float]] = field(default_factory=set)
    waiting: Waiting | None = None
    next_step: int = 0
    skipped: list[int] = field(default_factory=list)  # not yet reported
    skipped_all: list[int] = field(default_factory=list)
    evaluated: list[int] = field(default_factory=list)
    unreported: list[tuple[EvalResult, float]] = field(default_factory=list)  # (result, written_at)
    # (step, kind, sigma, seconds from checkpoint written to result reported), newest last.
    latencies: list[tuple[int, str, float, float]] = field(default_factory=list)
    thread: threading.Thread | None = None
    stream_done: bool = False
    dataset_states: Any = None  # (qpos, qvel) once loaded; False if unavailable

    @property
    def labels(self) -> tuple[str, str, str]:
        return (self.run_id, self.algorithm, self.task)


def load_dataset_states(
    follow: RunFollow, meta: dict[str, Any], step: int, data_dir: str | os.PathLike[str] | None
) -> dict[int, Any] | None:
    """The dataset states (row: (qpos, qvel)) the value estimate of the checkpoint at ``step``
    starts from, the rows the learner draws; None: initial states only. The run's dataset is
    loaded once (the learner's path, else the same file name under ``data_dir``)."""
    cfg = meta.get("train_config", {})
    plan = plan_from_meta(meta, step)
    if not plan.mc_dataset_states:
        return None
    if follow.dataset_states is None:
        follow.dataset_states = False
        name = str(cfg.get("dataset") or "") or str(meta.get("task", ""))
        from a2pr_core.data import load_dataset

        where = Path(data_dir) if data_dir is not None else None
        # The learner's path, else the same file name under our --data-dir (another machine
        # or container mounts the learner's datasets elsewhere).
        candidates = [name] + ([str(where / Path(name).name)] if where is not None and name else [])
        errors = []
        for candidate in candidates:
            try:
                data = load_dataset(candidate, data_dir=where, make_missing=False)
            except Exception as exc:
                errors.append(f"{candidate}: {exc}")
                continue
            if data.qpos is not None and data.qvel is not None:
                follow.dataset_states = (data.qpos, data.qvel)
            else:
                log.warning(
                    "run %s: dataset %s has no qpos/qvel; value estimates use initial states only",
                    follow.run_id,
                    candidate,
                )
            break
        else:
            log.warning(
                "run %s: dataset not available here (%s); value estimates use initial states only",
                follow.run_id,
                "; ".join(errors),
            )
    if not follow.dataset_states:
        return None
    qpos, qvel = follow.dataset_states
    return {r: (qpos[r], qvel[r]) for r in plan.dataset_rows(len(qpos))}  # the rows the learner draws
