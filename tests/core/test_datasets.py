"""Dataset loading: D4RL HDF5 (with and without next_observations), .npz, Minari; validation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from a2pr_core.data import DatasetError, DatasetNotFound, load_dataset, load_dataset_file
from a2pr_core.data.loaders import qlearning_arrays

from .conftest import write_d4rl


def test_hdf5_roundtrip(hopper_hdf5, hopper_arrays):
    ds = load_dataset(str(hopper_hdf5), env_id="Hopper-v5")
    assert len(ds) == len(hopper_arrays["observations"])
    assert ds.observations.dtype == np.float32 and ds.terminals.dtype == bool
    assert ds.qpos is not None and ds.qpos.shape == (len(ds), 6) and ds.qvel.shape == (len(ds), 6)
    assert np.array_equal(ds.next_observations, hopper_arrays["next_observations"])
    assert ds.metadata["env_id"] == "Hopper-v5"


def test_next_observations_derived_like_qlearning_dataset(tmp_path, hopper_arrays):
    path = write_d4rl(tmp_path / "noname.hdf5", hopper_arrays, with_next=False)
    ds = load_dataset_file(path)
    timeouts = hopper_arrays["timeouts"]
    keep = np.flatnonzero(~timeouts[:-1])
    assert len(ds) == len(keep)
    assert np.array_equal(ds.observations, hopper_arrays["observations"][keep])
    assert np.array_equal(ds.next_observations, hopper_arrays["observations"][keep + 1])
    # time-outs are never terminals
    assert np.array_equal(ds.terminals, hopper_arrays["terminals"][keep])


def test_qlearning_hand_example():
    arrays = {
        "observations": np.arange(5, dtype=np.float32).reshape(5, 1),
        "actions": np.zeros((5, 1), np.float32),
        "rewards": np.arange(5, dtype=np.float32),
        "terminals": np.array([0, 0, 0, 1, 0], bool),
        "timeouts": np.array([0, 1, 0, 0, 0], bool),
    }
    out = qlearning_arrays(arrays, "x")
    # row 1 is a time-out (dropped), row 4 is last (dropped)
    assert out["observations"].ravel().tolist() == [0, 2, 3]
    assert out["next_observations"].ravel().tolist() == [1, 3, 4]
    assert out["terminals"].tolist() == [False, False, True]


def test_npz_and_pickle_refused(tmp_path, hopper_arrays):
    p = tmp_path / "d.npz"
    np.savez(p, **{k: v for k, v in hopper_arrays.items()})
    assert len(load_dataset(str(p))) == len(hopper_arrays["observations"])
    evil = tmp_path / "evil.npz"
    np.savez(evil, observations=np.array([{"a": 1}], dtype=object))
    with pytest.raises(DatasetError, match="object arrays"):
        load_dataset(str(evil))


def _mutate(arrays, key, fn):
    out = dict(arrays)
    out[key] = fn(arrays[key].copy())
    return out


@pytest.mark.parametrize(
    "mutation, match",
    [
        (lambda a: {k: v for k, v in a.items() if k != "rewards"}, r"missing key\(s\) \['rewards'\]"),
        (lambda a: _mutate(a, "actions", lambda x: x[:-3]), r"key 'actions' has \d+ rows but 'observations' has"),
        (lambda a: _mutate(a, "rewards", lambda x: (x.__setitem__(7, np.nan), x)[1]), r"key 'rewards' row 7 holds NaN"),
        (
            lambda a: _mutate(a, "observations", lambda x: (x.__setitem__((11, 2), np.inf), x)[1]),
            r"'observations' row 11",
        ),
        (lambda a: _mutate(a, "actions", lambda x: x.astype("S8")), r"'actions' has dtype"),
        (lambda a: _mutate(a, "actions", lambda x: x[:, :1].ravel()), r"'actions' has shape"),
        (lambda a: _mutate(a, "terminals", lambda x: x.astype(np.float32) * 2), r"'terminals' row \d+ is"),
    ],
)
def test_validation_names_key_and_row(tmp_path, hopper_arrays, mutation, match):
    path = write_d4rl(tmp_path / "bad.hdf5", mutation(hopper_arrays))
    with pytest.raises(DatasetError, match=match):
        load_dataset(str(path))


def test_observation_size_must_match_environment(tmp_path, hopper_arrays):
    path = write_d4rl(tmp_path / "h.hdf5", hopper_arrays)
    with pytest.raises(DatasetError, match=r"'observations' has 11 columns but the environment's observations have 17"):
        load_dataset(str(path), env_id="HalfCheetah-v5")


def test_corrupt_and_truncated_files_are_clear_errors(tmp_path, hopper_hdf5):
    junk = tmp_path / "junk.hdf5"
    junk.write_bytes(b"not an hdf5 file at all" * 10)
    with pytest.raises(DatasetError, match="cannot read as HDF5"):
        load_dataset(str(junk))
    data = hopper_hdf5.read_bytes()
    cut = tmp_path / "cut.hdf5"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError):
        load_dataset(str(cut))
    with pytest.raises(DatasetNotFound):
        load_dataset(str(tmp_path / "missing.hdf5"))


def test_minari_dataset_written_by_datacollector(tmp_path, monkeypatch):
    import gymnasium as gym
    import minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    env = minari.DataCollector(gym.make("Hopper-v5"))
    rng = np.random.default_rng(0)
    steps = 0
    for ep in range(3):
        env.reset(seed=ep)
        for _ in range(40):
            _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 3).astype(np.float32))
            steps += 1
            if term or trunc:
                break
    env.create_dataset(
        dataset_id="a2prtest/hopper-random-v0",
        algorithm_name="random",
        author="a2pr",
        author_email="a2pr@example.org",
        code_permalink="https://example.org/a2pr",
    )
    env.close()
    ds = load_dataset("minari:a2prtest/hopper-random-v0", env_id="Hopper-v5")
    assert len(ds) == steps
    assert ds.observations.shape[1] == 11
    assert ds.metadata["env_id"] == "Hopper-v5"
    # next_observations continue the episode
    assert np.array_equal(ds.observations[1], ds.next_observations[0])
    with pytest.raises(DatasetNotFound):
        load_dataset("minari:a2prtest/nope-v0")


def test_transition_buffer_rows_hold_each_transition_and_batches_are_its_fields():
    from a2pr_core.bench.learner import synthetic_dataset
    from a2pr_core.data.dataset import ObservationNormalizer, TransitionBuffer

    ds = synthetic_dataset(300, 5, 2)
    ds.terminals[::7] = True
    norm = ObservationNormalizer.from_observations(ds.observations)
    buf = TransitionBuffer(ds, norm, torch.device("cpu"))
    assert buf.size == 300 and buf.rows.shape == (300, 5 + 2 + 5 + 2) and buf.rows.dtype == torch.float32
    gen = torch.Generator().manual_seed(3)
    batch = buf.sample(64, gen)
    idx = torch.randint(0, 300, (64,), generator=torch.Generator().manual_seed(3)).numpy()  # the same draw
    np.testing.assert_array_equal(batch.observations.numpy(), norm.normalize(ds.observations[idx]))
    np.testing.assert_array_equal(batch.next_observations.numpy(), norm.normalize(ds.next_observations[idx]))
    np.testing.assert_array_equal(batch.actions.numpy(), ds.actions[idx])
    np.testing.assert_array_equal(batch.rewards.numpy(), ds.rewards[idx].reshape(-1, 1))
    np.testing.assert_array_equal(batch.dones.numpy(), ds.terminals[idx].reshape(-1, 1).astype(np.float32))
    stacked = buf.gather(torch.as_tensor(np.stack([idx, idx[::-1].copy()])))  # (S, B) indices
    assert stacked.observations.shape == (2, 64, 5) and stacked.rewards.shape == (2, 64, 1)
    np.testing.assert_array_equal(stacked.actions[1].numpy(), ds.actions[idx[::-1]])


def test_random_bytes_named_npz_are_called_corrupt_not_pickled(tmp_path):
    p = tmp_path / "noise.npz"
    p.write_bytes(np.random.default_rng(0).bytes(100))
    with pytest.raises(DatasetError) as err:
        load_dataset(str(p))
    message = str(err.value)
    assert str(p) in message and "not a zip archive" in message and "object arrays" not in message
    truncated = tmp_path / "truncated.npz"
    np.savez(tmp_path / "whole.npz", observations=np.zeros((50, 11), np.float32))
    truncated.write_bytes((tmp_path / "whole.npz").read_bytes()[:200])  # the zip signature, then cut
    with pytest.raises(DatasetError, match=r"truncated\.npz: cannot read as \.npz \(corrupt or truncated"):
        load_dataset(str(truncated))
