"""Tiny D4RL-layout datasets built with h5py (real library, real format)."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from a2pr_core.data.factory.smoke import random_hopper_arrays


def write_d4rl(path: Path, arrays: dict[str, np.ndarray], with_next: bool = True) -> Path:
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            if k in ("qpos", "qvel"):
                f[f"infos/{k}"] = v
            elif k == "next_observations" and not with_next:
                continue
            else:
                f[k] = v
    return path


@pytest.fixture(scope="session")
def hopper_arrays() -> dict[str, np.ndarray]:
    return random_hopper_arrays(1500, 0, horizon=100, with_state=True)


@pytest.fixture
def hopper_hdf5(tmp_path: Path, hopper_arrays: dict[str, np.ndarray]) -> Path:
    return write_d4rl(tmp_path / "hopper-random-tiny.hdf5", hopper_arrays)
