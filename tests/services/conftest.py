"""Service-test fixtures: a tiny D4RL-layout hopper dataset and a real learner on 127.0.0.1."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np
import pytest

from a2pr_core.data.factory.smoke import random_hopper_arrays


def tiny_hopper_arrays(n: int = 600, seed: int = 0, horizon: int = 50) -> dict[str, np.ndarray]:
    """Random-action Hopper-v5 transitions in D4RL layout (float32 arrays, bool flags)."""
    return random_hopper_arrays(n, seed, horizon)


@pytest.fixture(scope="session")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A data directory holding ``tiny-hopper.hdf5`` (600 transitions, obs 11, act 3)."""
    directory = tmp_path_factory.mktemp("datasets")
    with h5py.File(directory / "tiny-hopper.hdf5", "w") as f:
        for k, v in tiny_hopper_arrays().items():
            f[k] = v
    return directory


# Fast settings for a real A2PR run on the tiny dataset.
FAST_OVERRIDES = {"batch_size": 32}


@pytest.fixture
def learner(tmp_path: Path, data_dir: Path) -> Iterator[object]:
    """A real learner (gRPC + metrics) on 127.0.0.1 with free ports; stopped afterwards."""
    from services.learner.server import serve

    server = serve(port=0, root_dir=tmp_path / "root", metrics_port=0, data_dir=data_dir, max_active_runs=2)
    try:
        yield server
    finally:
        server.stop()
