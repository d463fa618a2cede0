"""Evaluator fixtures: one local Ray cluster (2 CPUs, 127.0.0.1) and one actor pool per
session, and a checkpoint of an untrained A2PR agent for Hopper-v5."""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

HOPPER_REF = (-20.272305, 3234.3)
_ALGO: object = None


def make_checkpoint(step: int = 5000, noise_sigmas: tuple[float, ...] = (0.5,), **train: object) -> bytes:
    """A real checkpoint (untrained A2PR, official architecture, Hopper-v5): a random policy
    falls within ~35 steps, so rollouts are short."""
    from a2pr_core.algos import build_algorithm
    from a2pr_core.checkpoint import checkpoint_bytes
    from a2pr_core.config import TrainConfig
    from a2pr_core.data.dataset import ObservationNormalizer

    fields: dict[str, object] = {"eval_every": 100, "checkpoint_every": 100, "eval_episodes": 4, "mc_states": 4}
    fields.update(train)
    cfg = TrainConfig(
        algo="a2pr", task="hopper-medium-replay", steps=10_000, seed=3, noise_sigmas=noise_sigmas, **fields
    )  # type: ignore[arg-type]  # fields are TrainConfig's own
    global _ALGO
    if _ALGO is None:  # building the networks takes seconds: once per session
        _ALGO = build_algorithm("a2pr", cfg.algo_config(), 11, 3, 1.0, "cpu", 0)
    algo = _ALGO
    return checkpoint_bytes(
        algo,
        step=step,
        train_config=cfg,
        normalizer=ObservationNormalizer.identity(11),
        env_id="Hopper-v5",
        ref_min_score=HOPPER_REF[0],
        ref_max_score=HOPPER_REF[1],
    )


@pytest.fixture(scope="session")
def checkpoint() -> bytes:
    return make_checkpoint()


@pytest.fixture(scope="package")
def ray_cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """A local Ray (2 CPUs, no dashboard, loopback, its own temp dir) shared by the evaluator's
    tests, shut down after them: tests elsewhere start clusters of their own (a learner that
    joins a multi-node cluster cannot while this process holds a connection to this one)."""
    import ray

    from services.evaluator.pool import init_ray

    if ray.is_initialized():  # another fixture started one: share it
        yield
        return
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    temp = Path("/tmp") / f"a2pr-ray-{os.getpid()}"  # short: Ray's socket paths have a length limit
    init_ray(num_cpus=2, temp_dir=str(temp))
    try:
        yield
    finally:
        ray.shutdown()


@pytest.fixture(scope="package")
def pool(ray_cluster: None) -> Iterator[object]:
    """Two evaluator actors (both CPUs of the session's Ray), shared by the evaluator tests (a
    test that kills one leaves a replacement); released after this package's tests."""
    from services.evaluator.pool import EvaluatorPool

    p = EvaluatorPool(2, base_seed=0)
    p.wait_ready()
    try:
        yield p
    finally:
        p.close()


@contextlib.contextmanager
def running_evaluator(address: str, wait_s: float = 90.0, **kwargs: Any) -> Iterator[Any]:
    """``run_evaluator(address, **kwargs)`` on a thread: yields its driver once it follows the
    learner (``on_ready``), then stops it and checks that it ended."""
    from services.evaluator.driver import run_evaluator

    ready: list[Any] = []
    stop = threading.Event()
    thread = threading.Thread(
        target=run_evaluator,
        args=(address,),
        kwargs=dict(kwargs, stop_event=stop, on_ready=ready.append),
        daemon=True,
    )
    thread.start()
    try:
        deadline = time.monotonic() + wait_s
        while not ready and thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert ready and thread.is_alive(), "the evaluator did not come up (or stopped)"
        yield ready[0]
    finally:
        stop.set()
        thread.join(timeout=60)
    assert not thread.is_alive(), "the evaluator did not stop"
