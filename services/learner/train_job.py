"""Train one run: the steps a run's thread and a run's process share.

``train_job`` loads the run's dataset, builds the core ``Trainer`` with the algorithm config
resolved when the run's spec was validated, and trains in the run's directory until the last
step or a stop. Where it runs is the caller's business: the learner's run thread calls it
with callbacks that write the registry and the telemetry sinks; the run process
(``run_process.py``) calls it with callbacks that send those messages down a pipe.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from a2pr_core.config import AlgoConfig, TrainConfig
from a2pr_core.envs.tasks import parse_task

if TYPE_CHECKING:
    from a2pr_core.training import TrainingCallbacksBase


@dataclass(frozen=True)
class TrainJob:
    """What training one run needs, resolved (picklable: a run process gets it as it is)."""

    train_config: TrainConfig
    algo_config: AlgoConfig  # train_config.algo_config(), resolved once
    dataset_source: str  # a file path under the data directory, or a factory name
    data_dir: Path
    make_missing_datasets: bool  # make a factory dataset that is not on disk yet
    run_dir: Path  # the trainer's output: checkpoints/, metrics.jsonl, evals.jsonl, config.json
    evaluate: bool  # evaluate in process on the protocol's schedule (evaluate_in_learner)


def train_job(
    job: TrainJob,
    callbacks: Sequence[TrainingCallbacksBase],
    stop_event: threading.Event,
    on_running: Callable[[], None] = lambda: None,
    evaluate_on_stop: Callable[[], bool] | None = None,
    trainer_factory: Callable[..., Any] | None = None,
) -> int:
    """Train ``job``; returns the final step, or -1 when ``stop_event`` was set before training began.

    ``on_running`` is called once the dataset is loaded and the trainer built (the run is
    RUNNING from then on). A stop checkpoints at the step reached; ``evaluate_on_stop()``
    says whether that checkpoint is evaluated as the run's last (a stop asked for, not a
    shutdown; only for a job that evaluates). ``trainer_factory`` stands in for ``Trainer``
    (tests, benchmarks: its signature without ``algo_config``).
    """
    # Imported here: a run process unpickles its TrainJob before it can tie its life to the learner's.
    from a2pr_core.data import load_dataset
    from a2pr_core.training import Trainer

    cfg = job.train_config
    dataset = load_dataset(
        job.dataset_source,
        data_dir=job.data_dir,
        env_id=parse_task(cfg.task).env_id,
        make_missing=job.make_missing_datasets,
        size=cfg.dataset_size or None,
    )
    if stop_event.is_set():
        return -1
    trainer: Any
    if trainer_factory is None:
        trainer = Trainer(
            cfg, dataset, job.run_dir, callbacks=callbacks, evaluate=job.evaluate, algo_config=job.algo_config
        )
    else:
        trainer = trainer_factory(cfg, dataset, job.run_dir, callbacks=callbacks, evaluate=job.evaluate)
    on_running()
    on_stop = {"evaluate_on_stop": evaluate_on_stop} if job.evaluate and evaluate_on_stop is not None else {}
    return int(trainer.run(stop_event=stop_event, **on_stop).final_step)
