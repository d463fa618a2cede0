"""Tiny D4RL-layout datasets built with h5py (real library, real format)."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest


def random_hopper_arrays(n: int = 1500, seed: int = 0, horizon: int = 100) -> dict[str, np.ndarray]:
    """Uniform-random-action Hopper-v5 transitions with qpos/qvel, episodes cut at ``horizon``."""
    env = gym.make("Hopper-v5")
    rng = np.random.default_rng(seed)
    keys = ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations", "qpos", "qvel")
    out: dict[str, list] = {k: [] for k in keys}
    obs, _ = env.reset(seed=seed)
    t = 0
    for _ in range(n):
        qpos = env.unwrapped.data.qpos.copy()
        qvel = env.unwrapped.data.qvel.copy()
        act = rng.uniform(-1, 1, 3).astype(np.float32)
        nxt, r, term, trunc, _ = env.step(act)
        t += 1
        timeout = bool(trunc or t >= horizon) and not term
        for k, v in zip(keys, (obs, act, r, term, timeout, nxt, qpos, qvel)):
            out[k].append(v)
        obs = nxt
        if term or timeout:
            obs, _ = env.reset()
            t = 0
    env.close()
    arrays = {k: np.asarray(v) for k, v in out.items()}
    arrays["observations"] = arrays["observations"].astype(np.float32)
    arrays["next_observations"] = arrays["next_observations"].astype(np.float32)
    arrays["rewards"] = arrays["rewards"].astype(np.float32)
    arrays["timeouts"][-1] = True
    return arrays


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
    return random_hopper_arrays()


@pytest.fixture
def hopper_hdf5(tmp_path: Path, hopper_arrays: dict[str, np.ndarray]) -> Path:
    return write_d4rl(tmp_path / "hopper-random-tiny.hdf5", hopper_arrays)
