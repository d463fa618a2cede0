"""The dataset catalog: names, cached paths, and ``make_dataset``.

A dataset is ``<env>-<kind>`` (``hopper-medium-replay``) for the MuJoCo environments, or
``maze``. Files are written in D4RL's HDF5 layout (see ``write_hdf5``) or as a Minari dataset,
under the data directory (``A2PR_DATA_DIR``), atomically, and reused unless ``force``. The
same name, size and seed give byte-identical arrays.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import shlex
import shutil
import tempfile
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import a2pr_core
from a2pr_core.data.factory import zoo
from a2pr_core.data.factory.collect import FIELDS, Transitions, collect
from a2pr_core.data.factory.policies import BatchPolicy, UniformPolicy
from a2pr_core.data.paths import atomic_path, default_data_dir
from a2pr_core.envs.tasks import ENVIRONMENTS, action_box, make_env, normalized_score, parse_task
from a2pr_core.extras import require

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1
FORMATS = ("hdf5", "minari")
MUJOCO_ENVS = ("hopper", "halfcheetah", "walker2d", "ant")
KINDS = ("random", "medium", "medium-replay", "expert", "medium-expert", "mixed")
DEFAULT_SIZE = 1_000_000
# D4RL's medium-replay sizes (the SAC replay buffer up to medium), and the paper's mixed size.
MEDIUM_REPLAY_SIZE = {"hopper": 402_000, "halfcheetah": 202_000, "walker2d": 302_000, "ant": 302_000}
MIXED_SIZE = 100_000
MIXED_EXPERT_SHARE = 0.01
MINARI_NAMESPACE = "a2pr"

_DESCRIPTIONS = {
    "random": "uniform random actions",
    "medium": "SAC snapshot at about a third of expert return, with its exploration noise",
    "medium-replay": "the SAC run's replay up to medium: warm-up random actions, then each snapshot",
    # The lean zoo ships the run's own replay buffer (its actions and reset seeds) instead.
    "medium-replay-literal": "the SAC run's literal replay buffer up to the medium snapshot",
    "expert": "the best SAC snapshot, with its exploration noise",
    "medium-expert": "medium then expert, half each (D4RL's 2M = 1M + 1M)",
    "mixed": "the paper's low-quality data: 99% random-policy and 1% expert-policy transitions",
}


class DataDirError(OSError):
    """The data directory cannot be written."""


@dataclass(frozen=True)
class DatasetInfo:
    """One dataset the factory can make."""

    name: str
    env_id: str
    kind: str
    default_size: int
    description: str


def list_datasets() -> list[DatasetInfo]:
    """Every dataset name ``make_dataset`` accepts."""
    out = []
    for env in MUJOCO_ENVS:
        for kind in KINDS:
            size = {
                "medium-replay": _medium_replay_size(env),
                "medium-expert": 2 * DEFAULT_SIZE,
                "mixed": MIXED_SIZE,
            }.get(kind, DEFAULT_SIZE)
            out.append(
                DatasetInfo(
                    f"{env}-{kind}",
                    ENVIRONMENTS[env].env_id,
                    kind,
                    size,
                    f"{ENVIRONMENTS[env].env_id}: {_DESCRIPTIONS[_description_key(env, kind)]}",
                )
            )
    from a2pr_core.data.factory.maze_data import MAZE_DEFAULT_SIZE, MAZE_VARIANT_TEXT

    for name, spread in MAZE_VARIANT_TEXT.items():  # the behaviour's spreads, and a second layout
        out.append(
            DatasetInfo(
                name,
                parse_task(name).env_id,
                "maze",
                MAZE_DEFAULT_SIZE,
                "multiple-target maze: noisy scripted controllers to (1,1), (6,1), (1,6) "
                f"in 5% / 45% / 50% of the transitions; {spread}",
            )
        )
    return out


def _shipped_manifest(env: str) -> dict | None:
    try:
        return zoo.load_manifest(env)
    except zoo.ZooPolicyMissing:
        return None


def _description_key(env: str, kind: str) -> str:
    if kind == "medium-replay" and "medium_replay" in (_shipped_manifest(env) or {}):
        return "medium-replay-literal"
    return kind


def _medium_replay_size(env: str) -> int:
    """The lean zoo's replay up to medium (its length), else D4RL's medium-replay size."""
    manifest = _shipped_manifest(env) or {}
    return int(manifest.get("medium_replay", {}).get("rows", MEDIUM_REPLAY_SIZE[env]))


def dataset_info(name: str) -> DatasetInfo:
    """The catalog entry of ``name`` (case-insensitive, a D4RL ``-v2`` suffix is ignored)."""
    key = re.sub(r"-v\d+$", "", str(name).strip().lower())
    for info in list_datasets():
        if info.name == key:
            return info
    names = [i.name for i in list_datasets()]
    raise ValueError(f"name: unknown dataset {name!r}; expected one of {names}")


def _check_size(size: int | None, info: DatasetInfo) -> int:
    if size is None:
        return info.default_size
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size <= 0:
        raise ValueError(f"size: expected a positive number of transitions, got {size!r}")
    return int(size)


def _check_fmt(fmt: str) -> str:
    if fmt not in FORMATS:
        raise ValueError(f"fmt: unknown format {fmt!r}; expected one of {list(FORMATS)}")
    return fmt


def _stem(info: DatasetInfo, size: int, seed: int) -> str:
    if size != info.default_size:
        return f"{info.name}-n{size}-s{seed}"
    return info.name if seed == 0 else f"{info.name}-s{seed}"


def minari_root(data_dir: Path | None = None) -> Path:
    """The MINARI_DATASETS_PATH-style root under the data directory."""
    return Path(data_dir or default_data_dir()) / "minari"


def minari_dataset_id(name: str, *, size: int | None = None, seed: int = 0) -> str:
    info = dataset_info(name)
    return f"{MINARI_NAMESPACE}/{_stem(info, _check_size(size, info), seed)}-v0"


def dataset_path(
    name: str, data_dir: Path | None = None, fmt: str = "hdf5", *, size: int | None = None, seed: int = 0
) -> Path:
    """Where ``make_dataset(name, size=size, seed=seed, fmt=fmt)`` keeps its output.

    An HDF5 file ``<data_dir>/<stem>.hdf5``, or a Minari dataset directory
    ``<data_dir>/minari/a2pr/<stem>-v0`` (load it with ``MINARI_DATASETS_PATH=<data_dir>/minari``).
    """
    info = dataset_info(name)
    size = _check_size(size, info)
    root = Path(data_dir) if data_dir is not None else default_data_dir()
    if _check_fmt(fmt) == "minari":
        return minari_root(root) / minari_dataset_id(name, size=size, seed=seed)
    return root / f"{_stem(info, size, seed)}.hdf5"


def _ensure_writable(directory: Path) -> None:
    try:
        directory.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".a2pr-write-probe.", dir=directory)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise DataDirError(
            f"data_dir: cannot write datasets to {directory} ({exc.strerror or exc}); pass a "
            f"writable --data-dir or set A2PR_DATA_DIR"
        ) from exc


def _default_command(name: str, size: int, seed: int, fmt: str, default_size: int) -> str:
    parts = ["a2pr", "data", "make", name]
    if size != default_size:
        parts += ["--size", str(size)]
    if seed:
        parts += ["--seed", str(seed)]
    if fmt != "hdf5":
        parts += ["--format", fmt]
    return shlex.join(parts)


def make_dataset(
    name: str,
    *,
    size: int | None = None,
    seed: int = 0,
    data_dir: Path | None = None,
    force: bool = False,
    fmt: str = "hdf5",
    progress: bool = True,
    command: str | None = None,
) -> Path:
    """Make (or reuse) dataset ``name``; returns its path (see ``dataset_path``).

    Raises ValueError for an unknown name, a size <= 0 or an unknown format,
    ``zoo.ZooPolicyMissing`` (a ValueError) when the behavior policy it needs is not trained,
    and DataDirError (an OSError) when the data directory cannot be written. An interrupted
    run leaves no file behind.
    """
    info = dataset_info(name)
    size = _check_size(size, info)
    fmt = _check_fmt(fmt)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    seed = int(seed)
    path = dataset_path(info.name, data_dir, fmt, size=size, seed=seed)
    if path.exists() and not force:
        logger.info("reusing %s (pass force=True / --force to regenerate)", path)
        return path
    _ensure_writable(path.parent if fmt == "hdf5" else minari_root(data_dir))
    t0 = time.monotonic()
    transitions, metadata = generate(info.name, size=size, seed=seed, progress=progress)
    seconds = time.monotonic() - t0
    metadata["command"] = command or _default_command(info.name, size, seed, fmt, info.default_size)
    metadata["generation_seconds"] = round(seconds, 2)
    metadata["transitions_per_second"] = round(size / max(seconds, 1e-9), 1)
    if fmt == "hdf5":
        write_hdf5(path, transitions.data, metadata)
    else:
        write_minari(path, transitions, metadata, data_dir)
    logger.info("wrote %s (%d transitions in %.1f s)", path, size, seconds)
    return path


# ---------------------------------------------------------------------------------------------
# Generation


def _split(size: int, parts: int) -> list[int]:
    base, extra = divmod(size, parts)
    return [base + (1 if i < extra else 0) for i in range(parts)]


def _concat(segments: list[Transitions]) -> Transitions:
    data = {k: np.concatenate([s.data[k] for s in segments]) for k in FIELDS}
    returns = [r for s in segments for r in s.episode_returns]
    lengths = [n for s in segments for n in s.episode_lengths]
    return Transitions(data=data, episode_returns=returns, episode_lengths=lengths)


def _summary(returns: list[float]) -> dict[str, float | int]:
    r = np.asarray(returns, dtype=np.float64)
    if r.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "count": 0}
    return {
        "mean": float(r.mean()),
        "std": float(r.std()),
        "count": int(r.size),
        "min": float(r.min()),
        "max": float(r.max()),
    }


def generate(name: str, *, size: int, seed: int, progress: bool = True) -> tuple[Transitions, dict]:
    """Collect dataset ``name`` in memory; returns the transitions and their metadata."""
    info = dataset_info(name)
    if info.kind == "maze":
        return _generate_maze(size, seed, progress, info.name)
    env = info.name.split("-", 1)[0]
    kind = info.kind
    env_id = info.env_id
    spec = ENVIRONMENTS[env]

    def env_fn():
        return make_env(env_id)

    space = action_box(env_id)
    uniform = UniformPolicy(np.asarray(space.low, np.float64), np.asarray(space.high, np.float64))
    manifest = {} if kind == "random" else zoo.load_manifest(env)
    # Each segment draws from its own seed (seed, segment index): segments never share noise.
    plan: list[tuple[str, BatchPolicy, int]]  # (description, policy, transitions)
    if kind == "random":
        plan = [("uniform random actions", uniform, size)]
    elif kind in ("medium", "expert"):
        plan = [
            (
                f"zoo {env} {kind} ({manifest[kind]['file']}), stochastic",
                zoo.zoo_policy(env, kind, stochastic=True),
                size,
            )
        ]
    elif kind == "medium-expert":
        half = _split(size, 2)
        plan = [
            (
                f"zoo {env} medium ({manifest['medium']['file']}), stochastic",
                zoo.zoo_policy(env, "medium", stochastic=True),
                half[0],
            ),
            (
                f"zoo {env} expert ({manifest['expert']['file']}), stochastic",
                zoo.zoo_policy(env, "expert", stochastic=True),
                half[1],
            ),
        ]
    elif kind == "mixed":
        n_expert = max(1, int(round(MIXED_EXPERT_SHARE * size))) if size > 1 else 0
        plan = [("uniform random actions", uniform, size - n_expert)]
        if n_expert:
            plan.append(
                (
                    f"zoo {env} expert ({manifest['expert']['file']}), stochastic",
                    zoo.zoo_policy(env, "expert", stochastic=True),
                    n_expert,
                )
            )
    elif kind == "medium-replay" and "medium_replay" in manifest:
        return _literal_medium_replay(info.name, env, manifest, size, seed)
    elif kind == "medium-replay":
        chain = zoo.replay_chain(env)
        medium_step = manifest["medium"]["step"]
        # Replay up to medium: each policy collected the steps up to the next snapshot.
        steps = [0] + [int(f[len("step_") : -len(".safetensors")]) for f, _ in chain[1:]]
        chosen = [c for c, s in zip(chain, steps) if s < medium_step] or chain
        sizes = _split(size, len(chosen))
        plan = []
        for (label, policy), n in zip(chosen, sizes):
            desc = (
                "uniform random actions (SAC warm-up)"
                if label == "random"
                else f"zoo {env} snapshot {label}, stochastic"
            )
            if n > 0:
                plan.append((desc, policy, n))
    else:  # pragma: no cover - the catalog lists no other kind
        raise ValueError(f"kind: unknown dataset kind {kind!r}")

    segments = []
    for i, (_desc, segment_policy, n) in enumerate(plan):
        segments.append(
            collect(
                env_fn, segment_policy, n, seed=(seed, i), progress=progress, desc=f"{info.name} {i + 1}/{len(plan)}"
            )
        )
    transitions = _concat(segments)
    returns = _summary(transitions.episode_returns)
    metadata = {
        "env_id": env_id,
        "task": info.name,
        "kind": kind,
        "policy": "; ".join(f"{n} transitions: {d}" for d, _, n in plan),
        "segments": [{"policy": d, "size": n, "seed": [seed, i]} for i, (d, _, n) in enumerate(plan)],
        "seed": seed,
        "size": size,
        "ref_min_score": spec.ref_min_score,
        "ref_max_score": spec.ref_max_score,
        "ref_scores_source": "D4RL (measured on the v2 environments)",
        "episode_returns": returns,
        "normalized_score": (
            normalized_score(returns["mean"], spec.ref_min_score, spec.ref_max_score) if returns["count"] else None
        ),
    }
    if manifest:
        metadata["zoo"] = {
            "trained_steps": manifest["trained_steps"],
            "expert": manifest["expert"],
            "medium": manifest["medium"],
            "random": manifest["random"],
            "sha256": manifest["sha256"],
        }
    return transitions, _stamp(metadata)


def _literal_medium_replay(name: str, env: str, manifest: dict, size: int, seed: int) -> tuple[Transitions, dict]:
    """The lean run's replay buffer up to medium, rebuilt through MuJoCo: its first ``size`` rows.

    Nothing here is random (the rows are the buffer's), so ``seed`` only names the file.
    """
    rows = int(manifest["medium_replay"]["rows"])
    if size > rows:
        raise ValueError(f"size: {name} is the zoo run's replay up to medium, {rows} transitions; got {size}")
    full = zoo.medium_replay(env)
    assert full is not None
    data = {k: full[k][:size] for k in FIELDS}
    ended = full["ended"][:size]
    if not (data["terminals"][-1] or data["timeouts"][-1]):
        data["timeouts"][-1] = True  # the cut at size ends the last episode
    returns, lengths, start = [], [], 0
    for end in np.flatnonzero(ended):  # whole episodes only
        returns.append(float(data["rewards"][start : end + 1].astype(np.float64).sum()))
        lengths.append(int(end + 1 - start))
        start = int(end) + 1
    transitions = Transitions(data=data, episode_returns=returns, episode_lengths=lengths)
    spec = ENVIRONMENTS[env]
    summary = _summary(returns)
    desc = (
        f"zoo {env} lean SAC replay buffer, env steps 0-{size} of the run "
        f"(medium snapshot at {manifest['medium']['step']}), rebuilt from {manifest['medium_replay']['file']}"
    )
    metadata = {
        "env_id": spec.env_id,
        "task": name,
        "kind": "medium-replay",
        "policy": f"{size} transitions: {desc}",
        "segments": [{"policy": desc, "size": size, "seed": None}],
        "seed": seed,
        "size": size,
        "ref_min_score": spec.ref_min_score,
        "ref_max_score": spec.ref_max_score,
        "ref_scores_source": "D4RL (measured on the v2 environments)",
        "episode_returns": summary,
        "normalized_score": (
            normalized_score(summary["mean"], spec.ref_min_score, spec.ref_max_score) if summary["count"] else None
        ),
        "zoo": {
            "trained_steps": manifest["trained_steps"],
            "expert": manifest["expert"],
            "medium": manifest["medium"],
            "random": manifest["random"],
            "sha256": manifest["sha256"],
        },
    }
    return transitions, _stamp(metadata)


def _stamp(metadata: dict) -> dict:
    metadata["a2pr_version"] = a2pr_core.__version__
    metadata["format_version"] = FORMAT_VERSION
    return metadata


def _generate_maze(size: int, seed: int, progress: bool, name: str = "maze") -> tuple[Transitions, dict]:
    from a2pr_core.data.factory.maze_data import collect_maze, maze_variant
    from a2pr_core.envs.registration import layout_start

    spec = parse_task(name).env
    transitions, stats = collect_maze(
        size, seed, controller=maze_variant(name), start=layout_start(spec.env_id), progress=progress
    )
    returns = _summary(transitions.episode_returns)
    metadata = {
        "env_id": spec.env_id,
        "task": name,
        "kind": "maze",
        "policy": "noisy scripted PD controllers through a random waypoint to one goal per episode",
        "seed": seed,
        "size": size,
        "ref_min_score": spec.ref_min_score,
        "ref_max_score": spec.ref_max_score,
        "ref_scores_source": "a2pr: random policy and noise-free controller to the reward-4 goal, "
        "100 episodes each (maze_data.maze_reference_scores)",
        "episode_returns": returns,
        "normalized_score": (
            normalized_score(returns["mean"], spec.ref_min_score, spec.ref_max_score) if returns["count"] else None
        ),
        "maze": stats,
    }
    return transitions, _stamp(metadata)


# ---------------------------------------------------------------------------------------------
# Writers


def write_hdf5(path: Path, data: dict[str, np.ndarray], metadata: dict) -> None:
    """Write D4RL's layout atomically; ``a2pr_metadata`` is a JSON root attribute."""
    import h5py

    with atomic_path(Path(path)) as tmp:
        with h5py.File(tmp, "w", track_order=True) as fh:
            for key in FIELDS:
                arr = data[key]
                fh.create_dataset(
                    key,
                    data=arr,
                    compression="gzip",
                    compression_opts=1,
                    shuffle=arr.ndim > 1 or arr.dtype != np.bool_,
                    chunks=True if arr.size else None,
                )
            fh.attrs["a2pr_metadata"] = json.dumps(metadata, allow_nan=True)


def read_metadata(path: Path) -> dict:
    """``a2pr_metadata`` of an HDF5 dataset, or ``metadata.json`` of a Minari dataset directory."""
    path = Path(path)
    if path.is_dir():
        return json.loads((path / "metadata.json").read_text())
    import h5py

    with h5py.File(path, "r") as fh:
        raw = fh.attrs.get("a2pr_metadata")
        if raw is None:
            return {}
        return json.loads(raw if isinstance(raw, str) else raw.decode())


def arrays_sha256(data: dict[str, np.ndarray]) -> str:
    """sha256 of a dataset's arrays (each field's name, dtype, shape and bytes, in ``FIELDS``
    order): the same for the same transitions whatever the file's metadata (timings) says."""
    import hashlib

    h = hashlib.sha256()
    for key in FIELDS:
        arr = np.ascontiguousarray(data[key])
        h.update(f"{key}:{arr.dtype.str}:{arr.shape};".encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def read_hdf5(path: Path) -> dict[str, np.ndarray]:
    """All arrays of an HDF5 dataset written by ``write_hdf5`` (for tests and ``data info``)."""
    import h5py

    with h5py.File(path, "r") as fh:
        return {k: fh[k][()] for k in FIELDS if k in fh}


@contextlib.contextmanager
def _minari_path(root: Path) -> Iterator[None]:
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def _episodes(transitions: Transitions) -> Iterator[dict[str, np.ndarray]]:
    d = transitions.data
    ends = np.flatnonzero(d["terminals"] | d["timeouts"])
    start = 0
    for end in ends:
        sl = slice(start, end + 1)
        yield {
            "observations": np.concatenate([d["observations"][sl], d["next_observations"][end : end + 1]]),
            "actions": d["actions"][sl],
            "rewards": d["rewards"][sl],
            "terminations": d["terminals"][sl],
            "truncations": d["timeouts"][sl],
        }
        start = int(end) + 1


def write_minari(path: Path, transitions: Transitions, metadata: dict, data_dir: Path | None) -> None:
    """Write a Minari dataset through the minari library, built in a temp root then renamed."""
    require("minari", "writing a Minari dataset")
    import minari
    from minari.data_collector import EpisodeBuffer

    root = minari_root(data_dir)
    root.mkdir(parents=True, exist_ok=True)
    dataset_id = f"{MINARI_NAMESPACE}/{path.name}"
    env_id = metadata["env_id"]
    if env_id.startswith("a2pr/"):
        import a2pr_core.envs.registration  # noqa: F401 (registers the a2pr/* env ids)
    buffers = [
        EpisodeBuffer(
            id=i,
            observations=ep["observations"],
            actions=ep["actions"],
            rewards=ep["rewards"],
            terminations=ep["terminations"],
            truncations=ep["truncations"],
            infos={},
        )
        for i, ep in enumerate(_episodes(transitions))
    ]
    env = make_env(env_id)
    tmp_root = Path(tempfile.mkdtemp(prefix=".minari-", dir=root))
    try:
        with _minari_path(tmp_root), warnings.catch_warnings():
            # Minari warns about missing e-mail/permalink/eval_env; the metadata says where it came from.
            warnings.simplefilter("ignore", UserWarning)
            minari.create_dataset_from_buffers(
                dataset_id=dataset_id,
                buffer=buffers,
                env=env,
                eval_env=env_id,
                algorithm_name=metadata["policy"],
                author="a2pr dataset factory",
                ref_min_score=metadata["ref_min_score"],
                ref_max_score=metadata["ref_max_score"],
                description=json.dumps(metadata),
            )
        built = tmp_root / MINARI_NAMESPACE / path.name
        # Minari's metadata.json plus ours, side by side.
        (built / "a2pr_metadata.json").write_text(json.dumps(metadata, indent=2))
        final_ns = root / MINARI_NAMESPACE
        final_ns.mkdir(parents=True, exist_ok=True)
        ns_meta = tmp_root / MINARI_NAMESPACE / "namespace_metadata.json"
        if ns_meta.exists() and not (final_ns / "namespace_metadata.json").exists():
            shutil.copyfile(ns_meta, final_ns / "namespace_metadata.json")
        if path.exists():
            shutil.rmtree(path)
        os.replace(built, path)
    finally:
        env.close()
        shutil.rmtree(tmp_root, ignore_errors=True)
