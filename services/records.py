"""Domain records of the service layer: runs, training progress, checkpoints, evaluation results.

Plain frozen dataclasses shared by the learner, the telemetry sinks, the evaluator and the CLI.
They mirror ``proto/a2pr/v1`` one to one; ``services.serde`` converts between the two,
so protobuf types stay at the gRPC and MCAP edges.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from a2pr_core.evaluation import EvalKind as _CoreEvalKind


class RunState(str, enum.Enum):
    """Lifecycle of a run (``a2pr.v1.RunState``)."""

    PENDING = "pending"
    RUNNING = "running"
    COMPLETED = "completed"
    STOPPED = "stopped"
    FAILED = "failed"
    INTERRUPTED = "interrupted"
    STOPPING = "stopping"  # StopTraining asked; it writes its final checkpoint, then STOPPED

    @property
    def ended(self) -> bool:
        """True for states a run leaves only by a restart of the learner (or never)."""
        return self in (RunState.COMPLETED, RunState.STOPPED, RunState.FAILED, RunState.INTERRUPTED)


# The three evaluations of docs/algorithm.md section 5 (``a2pr.v1.EvalKind``): the core's one enum.
EvalKind = _CoreEvalKind


@dataclass(frozen=True)
class TrainingSpec:
    """A StartTraining request as given (``a2pr.v1.TrainingSpec``): ``None`` means "the default".

    Each field but ``evaluate_in_learner`` is a field of ``a2pr_core.config.TrainConfig``
    (``algorithm`` is its ``algo``), which defines its default and bounds.
    """

    algorithm: str
    task: str
    dataset: str = ""
    dataset_size: int | None = None
    steps: int = 0
    seed: int | None = None
    overrides: Mapping[str, Any] = field(default_factory=dict)
    checkpoint_every: int | None = None
    eval_every: int | None = None
    log_every: int | None = None
    eval_episodes: int | None = None
    mc_states: int | None = None
    mc_dataset_states: int | None = None
    noise_sigmas: tuple[float, ...] = ()
    evaluate_in_learner: bool = False
    keep_checkpoints: int | None = None

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["overrides"] = dict(self.overrides)
        out["noise_sigmas"] = list(self.noise_sigmas)
        return out

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> TrainingSpec:
        known = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: v for k, v in values.items() if k in known}
        kwargs["noise_sigmas"] = tuple(kwargs.get("noise_sigmas", ()))
        kwargs["overrides"] = dict(kwargs.get("overrides", {}))
        return cls(**kwargs)


# TrainConfig field -> TrainingSpec field, where the API names it differently.
SPEC_NAMES = {"algo": "algorithm"}


def spec_field(config_field: str) -> str:
    """The TrainingSpec name of a TrainConfig field (``algo`` -> ``algorithm``; ``overrides.x`` stays)."""
    head, dot, rest = config_field.partition(".")
    return SPEC_NAMES.get(head, head) + dot + rest


@dataclass(frozen=True)
class TrainingProgress:
    """Training progress at one step (``a2pr.v1.TrainingProgress``)."""

    step: int
    total_steps: int
    steps_per_second: float
    metrics: Mapping[str, float] = field(default_factory=dict)
    time: float = field(default_factory=time.time)


@dataclass(frozen=True)
class CheckpointInfo:
    """One checkpoint file written by the learner (``a2pr.v1.CheckpointInfo``)."""

    step: int
    size_bytes: int
    written_at: float
    file_name: str


def sigma_key(kind: EvalKind, noise_sigma: float) -> float:
    """The noise sigma that identifies a result: the given one for NOISY, 0 for the other kinds.

    Rounded to 9 decimals so that 0.1 reported from different float paths is one key.
    """
    return round(float(noise_sigma), 9) if kind is EvalKind.NOISY else 0.0


@dataclass(frozen=True)
class EvalResult:
    """One evaluation of one checkpoint (``a2pr.v1.EvalResult``); fields that do not apply to
    its kind are None. Identified by ``(run, step, kind, sigma_key(kind, noise_sigma))``."""

    step: int
    kind: EvalKind
    noise_sigma: float = 0.0
    episodes: int = 0
    mean_return: float | None = None
    std_return: float | None = None
    normalized_score: float | None = None
    q_estimate_mean: float | None = None
    mc_true_mean: float | None = None
    value_error_mean: float | None = None
    extra: Mapping[str, float] = field(default_factory=dict)
    evaluator: str = ""
    finished_at: float = 0.0
    duration_seconds: float = 0.0

    @property
    def key(self) -> tuple[int, str, float]:
        return (self.step, self.kind.value, sigma_key(self.kind, self.noise_sigma))

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["kind"] = self.kind.value
        out["extra"] = dict(self.extra)
        return out

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> EvalResult:
        known = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: v for k, v in values.items() if k in known}
        kwargs["kind"] = EvalKind(kwargs["kind"])
        kwargs["extra"] = dict(kwargs.get("extra", {}))
        return cls(**kwargs)


#: The headline figures of an evaluation result: ``EvalResult``'s optional float fields (None:
#: not a figure of that kind), the proto's optional doubles of the same names.
RESULT_FIGURES = (
    "mean_return",
    "std_return",
    "normalized_score",
    "q_estimate_mean",
    "mc_true_mean",
    "value_error_mean",
)


def eval_result_from_report(report: Any, evaluator: str = "", duration_seconds: float = 0.0) -> EvalResult:
    """An EvalResult from the core's ``a2pr_core.evaluation.EvalReport`` (``step``, ``kind``,
    ``metrics``, ``noise_sigma``): the known figures go to their fields, the episode count from
    ``metrics["episodes"]`` (or ``"states"`` for value reports), every other scalar to ``extra``."""
    metrics = dict(getattr(report, "metrics", {}) or {})
    kind = EvalKind(str(report.kind))
    count = metrics.pop("episodes", None)
    states = metrics.pop("states", None)
    if count is None:
        count = states
    elif states is not None:
        metrics["states"] = states
    fields = {name: float(metrics.pop(name)) for name in RESULT_FIGURES if name in metrics}
    extra = {k: float(v) for k, v in metrics.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    return EvalResult(
        step=int(report.step),
        kind=kind,
        noise_sigma=float(getattr(report, "noise_sigma", 0.0) or 0.0),
        episodes=int(count) if count is not None and math.isfinite(float(count)) else 0,
        extra=extra,
        evaluator=evaluator,
        finished_at=time.time(),
        duration_seconds=float(duration_seconds),
        **fields,
    )


@dataclass(frozen=True)
class RunInfo:
    """A training run as the registry knows it (``a2pr.v1.Run``)."""

    run_id: str
    state: RunState
    spec: TrainingSpec
    step: int = 0
    total_steps: int = 0
    last_checkpoint_step: int = -1
    created_at: float = 0.0
    updated_at: float = 0.0
    error: str = ""
    steps_per_second: float = 0.0
    latest_metrics: Mapping[str, float] = field(default_factory=dict)
    latest_evaluations: tuple[EvalResult, ...] = ()
    train_config: Mapping[str, Any] = field(default_factory=dict)
    algo_config: Mapping[str, Any] = field(default_factory=dict)
    mcap_files: tuple[str, ...] = ()


@dataclass(frozen=True)
class RunEvent:
    """One event of a watched run: exactly one of the four payloads is set."""

    run: RunInfo | None = None
    progress: TrainingProgress | None = None
    checkpoint: CheckpointInfo | None = None
    evaluation: EvalResult | None = None
    dropped_events: int = 0


@dataclass(frozen=True)
class CheckpointChunk:
    """A piece of a checkpoint file on its way to a stream consumer (``a2pr.v1.CheckpointChunk``)."""

    step: int
    offset: int
    data: bytes
    total_size: int
    last: bool
    sha256: str = ""
    info: CheckpointInfo | None = None
    skipped_steps: tuple[int, ...] = ()
    final: bool = False


@dataclass(frozen=True)
class CheckpointBlob:
    """A whole checkpoint reassembled from its chunks by the client."""

    step: int
    data: bytes
    info: CheckpointInfo | None
    skipped_steps: tuple[int, ...]
    final: bool
    sha256: str
