"""TensorBoardSink writes a run's training and evaluation scalars under its run id, as
TensorBoard's own reader (event_accumulator) reads them back; ``a2pr runs export --format
tensorboard`` replays a real MCAP file into the same tags."""

from __future__ import annotations

from pathlib import Path

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from services.cli.main import main
from services.records import EvalKind, EvalResult, TrainingProgress
from services.telemetry.tensorboard_sink import TensorBoardSink, export_tensorboard
from tests.services.telemetry.test_mcap_sink import _write_run


def scalars(run_dir: Path) -> dict[str, list[tuple[int, float, float]]]:
    """Every scalar series of the event files in ``run_dir``: tag -> [(step, value, wall time)]."""
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value, e.wall_time) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_scalars_of_training_and_every_evaluation_kind_read_back(tmp_path: Path) -> None:
    sink = TensorBoardSink(tmp_path, "run-7")
    sink.on_metrics(TrainingProgress(step=100, total_steps=200, steps_per_second=25.0, metrics={"critic_loss": 0.5}))
    sink.on_metrics(
        TrainingProgress(step=200, total_steps=200, steps_per_second=20.0, metrics={"critic_loss": 0.25}, time=1234.0)
    )
    sink.on_eval(EvalResult(step=200, kind=EvalKind.RETURNS, normalized_score=61.5, mean_return=2000.0, std_return=3.0))
    sink.on_eval(EvalResult(step=200, kind=EvalKind.VALUE, q_estimate_mean=9.0, mc_true_mean=7.5, value_error_mean=1.5))
    sink.on_eval(EvalResult(step=200, kind=EvalKind.NOISY, noise_sigma=0.1, normalized_score=40.0, mean_return=1.0))
    sink.close()
    sink.close()  # closing twice is harmless
    got = scalars(tmp_path / "run-7")
    assert got["train/critic_loss"][0][:2] == (100, 0.5) and got["train/critic_loss"][1][:2] == (200, 0.25)
    assert got["train/critic_loss"][1][2] == 1234.0  # the record's own wall time
    assert [v for _, v, _ in got["train/steps_per_second"]] == [25.0, 20.0]
    assert got["eval/normalized_score"][0][:2] == (200, 61.5)
    assert got["eval/std_return"][0][1] == 3.0
    assert got["value/value_error_mean"][0][:2] == (200, 1.5) and got["value/mc_true_mean"][0][1] == 7.5
    assert got["noisy/sigma_0.1/normalized_score"][0][:2] == (200, 40.0)
    assert sink.scalars == sum(len(v) for v in got.values()) == 12  # 4 train, 3 returns, 3 value, 2 noisy


def test_export_replays_the_mcap_file_and_replaces_an_earlier_export(tmp_path: Path) -> None:
    run_dir = tmp_path / "runs" / "r1"
    _write_run(run_dir).close()
    log_dir = tmp_path / "tb"
    first = export_tensorboard(run_dir, log_dir)
    second = export_tensorboard(run_dir, log_dir)  # again: one event file, each point once
    assert first == second
    assert len(list((log_dir / "r1").glob("events.out.tfevents.*"))) == 1
    got = scalars(log_dir / "r1")
    assert [(s, v) for s, v, _ in got["eval/normalized_score"]] == [(100, 100.0), (200, 200.0)]
    assert [(s, v) for s, v, _ in got["train/critic_loss"]] == [
        (100, pytest.approx(0.01)),
        (200, pytest.approx(0.005)),
    ]  # float32 in the file
    assert got["value/value_error_mean"][0][:2] == (100, 1.0)
    assert [s for s, _, _ in got["noisy/sigma_0.5/normalized_score"]] == [100, 200]
    assert got["eval/normalized_score"][0][2] == 1101.0  # finished_at of the result, from the MCAP record


def test_runs_export_format_tensorboard(tmp_path: Path) -> None:
    _write_run(tmp_path / "root" / "runs" / "r1").close()
    out = tmp_path / "tb"
    assert (
        main(["runs", "export", "r1", "--format", "tensorboard", "--root", str(tmp_path / "root"), "--out", str(out)])
        == 0
    )
    assert "eval/normalized_score" in scalars(out / "r1")
    assert main(["runs", "export", "r1", "--root", str(tmp_path / "root")]) == 2  # no format given


def test_a_learner_with_a_tensorboard_dir_writes_each_runs_scalars_live(tmp_path: Path, data_dir: Path) -> None:
    """`a2pr learner serve --tensorboard-dir DIR`: a real run's training scalars and a reported
    evaluation land under DIR/RUN_ID, read back with TensorBoard's reader."""
    import time

    from services.learner.client import LearnerClient
    from services.learner.server import serve

    tb = tmp_path / "tb"
    server = serve(port=0, root_dir=tmp_path / "root", metrics_port=None, data_dir=data_dir, tensorboard_dir=tb)
    try:
        with LearnerClient(server.address) as client:
            run = client.start(
                "td3bc", "hopper-random", 60, dataset="tiny-hopper.hdf5", checkpoint_every=30, log_every=20
            )
            deadline = time.monotonic() + 120
            while not client.get(run.run_id).state.ended and time.monotonic() < deadline:
                time.sleep(0.2)
            assert client.report(run.run_id, [EvalResult(step=60, kind=EvalKind.RETURNS, normalized_score=3.5)]) == (
                1,
                0,
            )
    finally:
        server.stop()  # closes every run's telemetry: the event file is flushed
    got = scalars(tb / run.run_id)
    assert [s for s, _, _ in got["train/critic_loss"]] == [20, 40, 60]
    assert got["eval/normalized_score"][0][:2] == (60, 3.5)
