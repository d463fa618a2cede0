"""``train_job``, the one "train a run" of the run thread and the run process, trains with the
algorithm config resolved when the spec was validated, and stops before training when asked."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from a2pr_core.config import A2PRConfig, TrainConfig
from a2pr_core.training import TrainingCallbacksBase
from services.learner.handler import LearnerHandler
from services.learner.train_job import TrainJob, train_job
from services.records import TrainingSpec


class Steps(TrainingCallbacksBase):
    def __init__(self) -> None:
        self.checkpoints: list[int] = []

    def on_checkpoint(self, step: int, path: Path) -> None:
        self.checkpoints.append(step)


@pytest.fixture
def resolved(tmp_path: Path, data_dir: Path):
    handler = LearnerHandler(tmp_path / "root", data_dir=data_dir, make_missing_datasets=False)
    try:
        yield handler.validate_spec(
            TrainingSpec(
                algorithm="a2pr",
                task="hopper-random",
                dataset="tiny-hopper.hdf5",
                steps=20,
                checkpoint_every=20,
                log_every=10,
                overrides={"batch_size": 32},
            )
        )
    finally:
        handler.close()


def _job(resolved, run_dir: Path, data_dir: Path) -> TrainJob:
    return TrainJob(
        resolved.train_config, resolved.algo_config, resolved.dataset_source, data_dir, False, run_dir, False
    )


def test_a_job_trains_with_the_config_resolved_at_validation(
    resolved, tmp_path: Path, data_dir: Path, monkeypatch
) -> None:
    assert isinstance(resolved.algo_config, A2PRConfig) and resolved.algo_config.batch_size == 32
    built = []
    resolve = TrainConfig.algo_config
    monkeypatch.setattr(TrainConfig, "algo_config", lambda self: built.append(1) or resolve(self))
    steps = Steps()
    running = []
    final = train_job(
        _job(resolved, tmp_path / "run", data_dir), [steps], threading.Event(), on_running=lambda: running.append(1)
    )
    assert final == 20 and steps.checkpoints == [20] and running == [1]
    assert built == []  # the trainer took the typed config; nothing rebuilt it from the overrides


def test_a_job_stopped_before_training_returns_minus_one(resolved, tmp_path: Path, data_dir: Path) -> None:
    stop = threading.Event()
    stop.set()
    running = []
    assert train_job(_job(resolved, tmp_path / "run", data_dir), [], stop, on_running=lambda: running.append(1)) == -1
    assert running == [] and not (tmp_path / "run").exists()
