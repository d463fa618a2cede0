"""Service-test fixtures: a tiny D4RL-layout hopper dataset and a real learner on 127.0.0.1."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np
import pytest


def tiny_hopper_arrays(n: int = 600, seed: int = 0, horizon: int = 50) -> dict[str, np.ndarray]:
    """Random-action Hopper-v5 transitions in D4RL layout (float32 arrays, bool flags)."""
    import gymnasium as gym

    env = gym.make("Hopper-v5")
    rng = np.random.default_rng(seed)
    keys = ("observations", "actions", "rewards", "terminals", "timeouts")
    out: dict[str, list] = {k: [] for k in keys}
    obs, _ = env.reset(seed=seed)
    t = 0
    for _ in range(n):
        act = rng.uniform(-1, 1, 3).astype(np.float32)
        nxt, r, term, trunc, _ = env.step(act)
        t += 1
        timeout = bool(trunc or t >= horizon) and not term
        for k, v in zip(keys, (obs, act, r, term, timeout)):
            out[k].append(v)
        obs = nxt
        if term or timeout:
            obs, _ = env.reset()
            t = 0
    env.close()
    arrays = {k: np.asarray(v) for k, v in out.items()}
    for k in ("observations", "actions", "rewards"):
        arrays[k] = arrays[k].astype(np.float32)
    arrays["terminals"] = arrays["terminals"].astype(bool)
    arrays["timeouts"] = arrays["timeouts"].astype(bool)
    arrays["timeouts"][-1] = True
    return arrays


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
