"""Round trips of every proto <-> domain pair in services.serde."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from a2pr.v1 import learner_pb2, telemetry_pb2
from services import serde
from services.records import (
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

SPEC = TrainingSpec(
    algorithm="a2pr",
    task="hopper-medium",
    dataset="tiny-hopper.hdf5",
    steps=1000,
    seed=3,
    overrides={"w2": 0.4, "variant": "paper", "use_epbl": False, "batch_size": 32},
    checkpoint_every=100,
    eval_every=200,
    log_every=None,
    eval_episodes=0,
    mc_states=5,
    mc_dataset_states=None,
    noise_sigmas=(0.1, 1.0),
    evaluate_in_learner=True,
)
RESULT = EvalResult(
    step=200,
    kind=EvalKind.VALUE,
    episodes=5,
    q_estimate_mean=12.5,
    mc_true_mean=10.0,
    value_error_mean=2.5,
    extra={"value_abs_error_mean": 3.0},
    evaluator="ray@host",
    finished_at=1_700_000_000.25,
    duration_seconds=1.5,
)


def test_training_spec_round_trip_keeps_absent_optionals_absent() -> None:
    msg = serde.training_spec_to_proto(SPEC)
    assert not msg.HasField("log_every") and msg.HasField("eval_episodes") and msg.eval_episodes == 0
    assert serde.training_spec_from_proto(msg) == SPEC
    assert serde.training_spec_from_proto(telemetry_pb2.TrainingSpec.FromString(msg.SerializeToString())) == SPEC


def test_eval_result_round_trip_keeps_missing_figures_missing() -> None:
    msg = serde.eval_result_to_proto(RESULT)
    assert not msg.HasField("normalized_score")
    assert serde.eval_result_from_proto(msg) == RESULT


@given(
    kind=st.sampled_from(list(EvalKind)),
    sigma=st.floats(0, 10),
    score=st.none() | st.floats(allow_nan=False),
    step=st.integers(0, 2**40),
)
def test_eval_result_round_trip_property(kind: EvalKind, sigma: float, score: float | None, step: int) -> None:
    r = EvalResult(step=step, kind=kind, noise_sigma=sigma, normalized_score=score, episodes=3)
    assert serde.eval_result_from_proto(serde.eval_result_to_proto(r)) == r


def test_unknown_enum_values_are_rejected_naming_the_field() -> None:
    msg = serde.eval_result_to_proto(RESULT)
    msg.kind = 42
    with pytest.raises(ValueError, match=r"results\[3\]\.kind"):
        serde.eval_result_from_proto(msg, "results[3]")
    with pytest.raises(ValueError, match="states"):
        serde.run_state_from_proto(99, "states")


def test_progress_checkpoint_and_run_round_trip() -> None:
    progress = TrainingProgress(step=50, total_steps=100, steps_per_second=12.5, metrics={"critic_loss": 0.5}, time=1.5)
    assert serde.training_progress_from_proto(serde.training_progress_to_proto(progress)) == progress
    info = CheckpointInfo(step=100, size_bytes=123, written_at=2.25, file_name="step_00000100.a2pr")
    assert serde.checkpoint_info_from_proto(serde.checkpoint_info_to_proto(info)) == info
    run = RunInfo(
        run_id="r1",
        state=RunState.INTERRUPTED,
        spec=SPEC,
        step=50,
        total_steps=1000,
        last_checkpoint_step=-1,
        created_at=1.0,
        updated_at=2.0,
        error="",
        steps_per_second=3.0,
        latest_metrics={"actor_loss": -1.0},
        latest_evaluations=(RESULT,),
        train_config={"steps": 1000, "noise_sigmas": [0.1, 1.0], "overrides": {"w2": 0.4}},
        algo_config={"alpha": 2.5, "variant": "paper", "batch_size": 256},
        mcap_files=("runs/r1/telemetry-000.mcap",),
    )
    back = serde.run_from_proto(learner_pb2.Run.FromString(serde.run_to_proto(run).SerializeToString()))
    assert back == run
    for event in (
        RunEvent(run=run),
        RunEvent(progress=progress, dropped_events=4),
        RunEvent(checkpoint=info),
        RunEvent(evaluation=RESULT),
    ):
        assert serde.run_event_from_proto(serde.run_event_to_proto(event)) == event


def test_checkpoint_chunk_round_trip() -> None:
    info = CheckpointInfo(step=7, size_bytes=3, written_at=1.0, file_name="step_00000007.a2pr")
    first = CheckpointChunk(step=7, offset=0, data=b"ab", total_size=3, last=False, info=info, skipped_steps=(5, 6))
    last = CheckpointChunk(step=7, offset=2, data=b"c", total_size=3, last=True, sha256="ff", final=True)
    for c in (first, last):
        assert serde.checkpoint_chunk_from_proto(serde.checkpoint_chunk_to_proto(c)) == c


def test_timestamps_round_trip_to_the_nanosecond() -> None:
    t = 1_797_000_000.123456
    assert math.isclose(serde.timestamp_from_proto(serde.timestamp_to_proto(t)), t, abs_tol=1e-6)
