"""Protobuf <-> domain conversions for ``a2pr.v1``, as ``x_to_proto`` / ``x_from_proto`` pairs.

The domain side is ``services.records``. ``x_from_proto`` does no validation beyond what the
wire format implies (an unknown enum value raises ``DecodeError`` naming the field); range and
consistency checks are the handler's job.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from google.protobuf import struct_pb2, timestamp_pb2

from a2pr.v1 import learner_pb2, telemetry_pb2
from services.records import (
    RESULT_FIGURES,
    CheckpointChunk,
    CheckpointInfo,
    EvalKind,
    EvalResult,
    RunEvent,
    RunInfo,
    RunState,
    TrainingProgress,
    TrainingSpec,
)


class DecodeError(ValueError):
    """A message cannot be represented in the domain (an unknown enum value); names the field."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


# ----------------------------------------------------------------------------------- scalars


def timestamp_to_proto(seconds: float) -> timestamp_pb2.Timestamp:
    whole = math.floor(seconds)
    nanos = int(round((seconds - whole) * 1e9))
    if nanos >= 1_000_000_000:
        whole, nanos = whole + 1, nanos - 1_000_000_000
    return timestamp_pb2.Timestamp(seconds=int(whole), nanos=nanos)


def timestamp_from_proto(ts: timestamp_pb2.Timestamp) -> float:
    return ts.seconds + ts.nanos / 1e9


def struct_to_proto(values: Mapping[str, Any]) -> struct_pb2.Struct:
    """A JSON-like mapping as a Struct (numbers become doubles: 256 comes back as 256.0)."""
    s = struct_pb2.Struct()
    s.update(_jsonable(dict(values)))
    return s


def struct_from_proto(s: struct_pb2.Struct) -> dict[str, Any]:
    """A Struct as a dict; integral numbers come back as ints (256.0 -> 256). A NaN or an
    infinity (which JSON cannot hold, but the wire can) comes back as that float, for the
    handler to refuse naming its field."""
    return {key: _value(v) for key, v in s.fields.items()}


def _value(v: struct_pb2.Value) -> Any:
    which = v.WhichOneof("kind")
    if which == "number_value":
        x = v.number_value
        return int(x) if math.isfinite(x) and x.is_integer() and abs(x) < 2**53 else x
    if which == "string_value":
        return v.string_value
    if which == "bool_value":
        return v.bool_value
    if which == "struct_value":
        return struct_from_proto(v.struct_value)
    if which == "list_value":
        return [_value(x) for x in v.list_value.values]
    return None


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


_RUN_STATES: dict[RunState, learner_pb2.RunState] = {
    RunState.PENDING: learner_pb2.RUN_STATE_PENDING,
    RunState.RUNNING: learner_pb2.RUN_STATE_RUNNING,
    RunState.COMPLETED: learner_pb2.RUN_STATE_COMPLETED,
    RunState.STOPPED: learner_pb2.RUN_STATE_STOPPED,
    RunState.FAILED: learner_pb2.RUN_STATE_FAILED,
    RunState.INTERRUPTED: learner_pb2.RUN_STATE_INTERRUPTED,
    RunState.STOPPING: learner_pb2.RUN_STATE_STOPPING,
}
_RUN_STATES_BACK: dict[int, RunState] = {v: k for k, v in _RUN_STATES.items()}

_EVAL_KINDS: dict[EvalKind, telemetry_pb2.EvalKind] = {
    EvalKind.RETURNS: telemetry_pb2.EVAL_KIND_RETURNS,
    EvalKind.VALUE: telemetry_pb2.EVAL_KIND_VALUE,
    EvalKind.NOISY: telemetry_pb2.EVAL_KIND_NOISY,
}
_EVAL_KINDS_BACK: dict[int, EvalKind] = {v: k for k, v in _EVAL_KINDS.items()}


def run_state_to_proto(state: RunState) -> learner_pb2.RunState:
    return _RUN_STATES[state]


def run_state_from_proto(value: int, field: str = "state") -> RunState:
    try:
        return _RUN_STATES_BACK[value]
    except KeyError:
        names = [learner_pb2.RunState.Name(v) for v in _RUN_STATES_BACK]
        raise DecodeError(field, f"unknown run state {value}; expected one of {names}") from None


def eval_kind_to_proto(kind: EvalKind) -> telemetry_pb2.EvalKind:
    return _EVAL_KINDS[kind]


def eval_kind_from_proto(value: int, field: str = "kind") -> EvalKind:
    try:
        return _EVAL_KINDS_BACK[value]
    except KeyError:
        names = [telemetry_pb2.EvalKind.Name(v) for v in _EVAL_KINDS_BACK]
        raise DecodeError(field, f"unknown evaluation kind {value}; expected one of {names}") from None


# ----------------------------------------------------------------------------------- records

# The TrainingSpec fields with presence (``optional`` in the proto): absent means "the default".
_OPTIONAL_SPEC_FIELDS = tuple(
    f.name for f in telemetry_pb2.TrainingSpec.DESCRIPTOR.fields if f.has_presence and f.message_type is None
)


def training_spec_to_proto(spec: TrainingSpec) -> telemetry_pb2.TrainingSpec:
    msg = telemetry_pb2.TrainingSpec(
        algorithm=spec.algorithm,
        task=spec.task,
        dataset=spec.dataset,
        steps=spec.steps,
        noise_sigmas=list(spec.noise_sigmas),
        evaluate_in_learner=spec.evaluate_in_learner,
    )
    for name in _OPTIONAL_SPEC_FIELDS:
        value = getattr(spec, name)
        if value is not None:
            setattr(msg, name, value)
    if spec.overrides:
        msg.overrides.CopyFrom(struct_to_proto(spec.overrides))
    return msg


def training_spec_from_proto(msg: telemetry_pb2.TrainingSpec) -> TrainingSpec:
    optional = {name: (getattr(msg, name) if msg.HasField(name) else None) for name in _OPTIONAL_SPEC_FIELDS}
    return TrainingSpec(
        algorithm=msg.algorithm,
        task=msg.task,
        dataset=msg.dataset,
        steps=msg.steps,
        overrides=struct_from_proto(msg.overrides),
        noise_sigmas=tuple(msg.noise_sigmas),
        evaluate_in_learner=msg.evaluate_in_learner,
        **optional,
    )


def training_progress_to_proto(p: TrainingProgress) -> telemetry_pb2.TrainingProgress:
    return telemetry_pb2.TrainingProgress(
        step=p.step,
        total_steps=p.total_steps,
        steps_per_second=p.steps_per_second,
        metrics=dict(p.metrics),
        time=timestamp_to_proto(p.time),
    )


def training_progress_from_proto(msg: telemetry_pb2.TrainingProgress) -> TrainingProgress:
    return TrainingProgress(
        step=msg.step,
        total_steps=msg.total_steps,
        steps_per_second=msg.steps_per_second,
        metrics=dict(msg.metrics),
        time=timestamp_from_proto(msg.time),
    )


def checkpoint_info_to_proto(info: CheckpointInfo) -> telemetry_pb2.CheckpointInfo:
    return telemetry_pb2.CheckpointInfo(
        step=info.step,
        size_bytes=info.size_bytes,
        written_at=timestamp_to_proto(info.written_at),
        file_name=info.file_name,
    )


def checkpoint_info_from_proto(msg: telemetry_pb2.CheckpointInfo) -> CheckpointInfo:
    return CheckpointInfo(
        step=msg.step,
        size_bytes=msg.size_bytes,
        written_at=timestamp_from_proto(msg.written_at),
        file_name=msg.file_name,
    )


def eval_result_to_proto(r: EvalResult) -> telemetry_pb2.EvalResult:
    msg = telemetry_pb2.EvalResult(
        step=r.step,
        kind=eval_kind_to_proto(r.kind),
        noise_sigma=r.noise_sigma,
        episodes=r.episodes,
        extra=dict(r.extra),
        evaluator=r.evaluator,
        duration_seconds=r.duration_seconds,
    )
    for name in RESULT_FIGURES:
        value = getattr(r, name)
        if value is not None:
            setattr(msg, name, value)
    if r.finished_at:
        msg.finished_at.CopyFrom(timestamp_to_proto(r.finished_at))
    return msg


def eval_result_from_proto(msg: telemetry_pb2.EvalResult, field: str = "result") -> EvalResult:
    optional = {name: (getattr(msg, name) if msg.HasField(name) else None) for name in RESULT_FIGURES}
    return EvalResult(
        step=msg.step,
        kind=eval_kind_from_proto(msg.kind, f"{field}.kind"),
        noise_sigma=msg.noise_sigma,
        episodes=msg.episodes,
        extra=dict(msg.extra),
        evaluator=msg.evaluator,
        finished_at=timestamp_from_proto(msg.finished_at) if msg.HasField("finished_at") else 0.0,
        duration_seconds=msg.duration_seconds,
        **optional,
    )


def run_config_to_proto(run: RunInfo) -> telemetry_pb2.RunConfig:
    return telemetry_pb2.RunConfig(
        run_id=run.run_id,
        spec=training_spec_to_proto(run.spec),
        train_config=struct_to_proto(run.train_config),
        algo_config=struct_to_proto(run.algo_config),
    )


def run_to_proto(run: RunInfo) -> learner_pb2.Run:
    return learner_pb2.Run(
        run_id=run.run_id,
        state=run_state_to_proto(run.state),
        spec=training_spec_to_proto(run.spec),
        step=run.step,
        total_steps=run.total_steps,
        last_checkpoint_step=run.last_checkpoint_step,
        created_at=timestamp_to_proto(run.created_at),
        updated_at=timestamp_to_proto(run.updated_at),
        error=run.error,
        steps_per_second=run.steps_per_second,
        latest_metrics=dict(run.latest_metrics),
        latest_evaluations=[eval_result_to_proto(r) for r in run.latest_evaluations],
        config=run_config_to_proto(run),
        mcap_files=list(run.mcap_files),
    )


def run_from_proto(msg: learner_pb2.Run) -> RunInfo:
    return RunInfo(
        run_id=msg.run_id,
        state=run_state_from_proto(msg.state),
        spec=training_spec_from_proto(msg.spec),
        step=msg.step,
        total_steps=msg.total_steps,
        last_checkpoint_step=msg.last_checkpoint_step,
        created_at=timestamp_from_proto(msg.created_at),
        updated_at=timestamp_from_proto(msg.updated_at),
        error=msg.error,
        steps_per_second=msg.steps_per_second,
        latest_metrics=dict(msg.latest_metrics),
        latest_evaluations=tuple(eval_result_from_proto(r) for r in msg.latest_evaluations),
        train_config=struct_from_proto(msg.config.train_config),
        algo_config=struct_from_proto(msg.config.algo_config),
        mcap_files=tuple(msg.mcap_files),
    )


def run_event_to_proto(event: RunEvent) -> learner_pb2.RunEvent:
    msg = learner_pb2.RunEvent(dropped_events=event.dropped_events)
    if event.run is not None:
        msg.run.CopyFrom(run_to_proto(event.run))
    elif event.progress is not None:
        msg.progress.CopyFrom(training_progress_to_proto(event.progress))
    elif event.checkpoint is not None:
        msg.checkpoint.CopyFrom(checkpoint_info_to_proto(event.checkpoint))
    elif event.evaluation is not None:
        msg.evaluation.CopyFrom(eval_result_to_proto(event.evaluation))
    return msg


def run_event_from_proto(msg: learner_pb2.RunEvent) -> RunEvent:
    which = msg.WhichOneof("event")
    dropped = msg.dropped_events
    if which == "run":
        return RunEvent(run=run_from_proto(msg.run), dropped_events=dropped)
    if which == "progress":
        return RunEvent(progress=training_progress_from_proto(msg.progress), dropped_events=dropped)
    if which == "checkpoint":
        return RunEvent(checkpoint=checkpoint_info_from_proto(msg.checkpoint), dropped_events=dropped)
    if which == "evaluation":
        return RunEvent(evaluation=eval_result_from_proto(msg.evaluation), dropped_events=dropped)
    return RunEvent(dropped_events=dropped)


def checkpoint_chunk_to_proto(c: CheckpointChunk) -> learner_pb2.CheckpointChunk:
    msg = learner_pb2.CheckpointChunk(
        step=c.step,
        offset=c.offset,
        data=c.data,
        total_size=c.total_size,
        last=c.last,
        sha256=c.sha256,
        skipped_steps=list(c.skipped_steps),
        final=c.final,
    )
    if c.info is not None:
        msg.info.CopyFrom(checkpoint_info_to_proto(c.info))
    return msg


def checkpoint_chunk_from_proto(msg: learner_pb2.CheckpointChunk) -> CheckpointChunk:
    return CheckpointChunk(
        step=msg.step,
        offset=msg.offset,
        data=msg.data,
        total_size=msg.total_size,
        last=msg.last,
        sha256=msg.sha256,
        info=checkpoint_info_from_proto(msg.info) if msg.HasField("info") else None,
        skipped_steps=tuple(msg.skipped_steps),
        final=msg.final,
    )
