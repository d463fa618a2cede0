"""A run's spec, checked and resolved once: the core's TrainConfig, the algorithm config built
from its overrides, and the dataset (a file of the data directory or a factory name).

What ``SpecChecker.validate`` returns is what the run's thread or process trains with; nothing
downstream builds the algorithm config again.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import re
from pathlib import Path
from typing import Any

from a2pr_core.config import API_DATASET_NAME_PATTERN, API_DATASET_NAMES, AlgoConfig, ConfigError, TrainConfig
from a2pr_core.data.factory import catalog
from a2pr_core.envs.tasks import parse_task
from services.learner.errors import InvalidArgument, NotFound, check_int, short
from services.records import TrainingSpec, spec_field

MAX_STEPS = 100_000_000
_DATASET_NAME = re.compile(API_DATASET_NAME_PATTERN)
_DATASET_SUFFIXES = (".hdf5", ".h5", ".npz")


@dataclasses.dataclass(frozen=True)
class ResolvedSpec:
    """A validated spec: the core's TrainConfig, the resolved algorithm config and the dataset."""

    train_config: TrainConfig
    algo_config: AlgoConfig  # train_config.algo_config(), resolved once, here
    dataset_source: str  # a file path under the data directory, or a factory name


class SpecChecker:
    """Validates specs for one learner: its data directory, step limit, device and precision."""

    def __init__(
        self, data_dir: Path, max_steps: int, device: str, matmul_precision: str, make_missing_datasets: bool
    ) -> None:
        self.data_dir = data_dir
        self.max_steps = max_steps
        self.device = device
        self.matmul_precision = matmul_precision
        self.make_missing_datasets = make_missing_datasets

    def validate(self, spec: TrainingSpec) -> ResolvedSpec:
        """Check every field of ``spec``; raise InvalidArgument/NotFound naming it.

        The checks are ``TrainConfig``'s (the core's one definition of each setting: bounds,
        choices, finite numbers, the algorithm's hyperparameters), plus only this service's
        own policy: its step limit, the dataset sandbox (a file of the data directory or a
        factory name) and a dataset that fits the task.
        """
        values: dict[str, Any] = {}
        for f in TrainConfig.api_fields():
            value = getattr(spec, spec_field(f.name))
            if value is not None:  # None: the default
                values[f.name] = value
        if isinstance(values.get("algo"), str):
            values["algo"] = values["algo"].lower()
        if isinstance(values.get("task"), str):
            with contextlib.suppress(ValueError):
                values["task"] = parse_task(values["task"]).name
        values["noise_sigmas"] = tuple(values.get("noise_sigmas", ()))
        values["overrides"] = dict(values.get("overrides", {}))
        # The training process's own settings are the learner's.
        values.update(device=self.device, matmul_precision=self.matmul_precision, threads=1)
        try:
            cfg = TrainConfig(**values)
            algo_config = cfg.algo_config()
        except ConfigError as exc:
            raise InvalidArgument(f"spec.{spec_field(exc.field)}", exc.message) from None
        check_int("spec.steps", cfg.steps, minimum=1, maximum=self.max_steps)  # this learner's limit
        source = self.resolve_dataset(cfg.dataset_name, cfg.dataset_size)
        self.check_dataset_fits(source, cfg)
        train_config = dataclasses.replace(cfg, dataset=source)
        return ResolvedSpec(train_config, algo_config, source)

    def check_dataset_fits(self, source: str, cfg: TrainConfig) -> None:
        """Refuse a dataset made for another environment than the task's, before the run starts."""
        task = parse_task(cfg.task)
        if not Path(source).is_absolute():  # a factory name: the catalog knows its environment
            env_id = catalog.dataset_info(source).env_id
            if env_id != task.env_id:
                raise InvalidArgument(
                    "spec.dataset", f"dataset {source!r} is for {env_id}; task {task.name!r} evaluates on {task.env_id}"
                )
            return
        name = Path(source).name
        try:
            obs_dim, act_dim = dataset_dims(Path(source))
        except Exception:
            return
        want_obs, want_act = env_dims(task.env_id)
        if (obs_dim, act_dim) != (want_obs, want_act):
            raise InvalidArgument(
                "spec.dataset",
                f"dataset file {name!r} has observations of size {obs_dim} and actions of size {act_dim}; task "
                f"{task.name!r} ({task.env_id}) needs {want_obs} and {want_act}",
            )

    def resolve_dataset(self, name: str, size: int = 0) -> str:
        """A dataset name -> a file under the data directory or a known factory name."""
        field = "spec.dataset"
        if not isinstance(name, str) or not _DATASET_NAME.fullmatch(name) or ".." in name:
            raise InvalidArgument(
                field,
                f"expected {API_DATASET_NAMES}, got {short(name)}",
            )
        candidates = [self.data_dir / name]
        if not name.lower().endswith(_DATASET_SUFFIXES):
            candidates += [self.data_dir / f"{name}{suffix}" for suffix in _DATASET_SUFFIXES]
        for path in candidates:
            resolved = path.resolve()
            if resolved.is_file() and resolved.is_relative_to(self.data_dir):
                if size:
                    raise InvalidArgument(
                        "spec.dataset_size", f"applies to factory datasets only; {name!r} is a file, used whole"
                    )
                return str(resolved)
        if name.lower().endswith(_DATASET_SUFFIXES):
            raise NotFound(field, f"no dataset file {name!r} in the learner's data directory")
        try:
            path = Path(catalog.dataset_path(name, self.data_dir, size=size or None))
        except (ValueError, KeyError, FileNotFoundError):
            raise NotFound(
                field, f"no dataset {name!r}: neither a file in the learner's data directory nor a factory name"
            ) from None
        if not path.is_file() and not self.make_missing_datasets:
            size_flag = f" --size {size}" if size else ""
            raise NotFound(field, f"dataset {name!r} has not been made yet (a2pr data make {name}{size_flag})")
        return name


@functools.lru_cache(maxsize=32)
def env_dims(env_id: str) -> tuple[int, int]:
    """Observation and action sizes of an environment (made once per learner and env id)."""
    from a2pr_core.envs.tasks import make_env

    env = make_env(env_id)
    try:
        obs, act = env.observation_space.shape, env.action_space.shape
        assert obs is not None and act is not None
        return int(math.prod(obs)), int(math.prod(act))
    finally:
        env.close()


def dataset_dims(path: Path) -> tuple[int, int]:
    """Observation and action sizes of a D4RL-layout file, from its headers (no data is read)."""
    if path.suffix.lower() == ".npz":
        import zipfile

        import numpy as np

        dims = []
        with zipfile.ZipFile(path) as z:
            for key in ("observations", "actions"):
                with z.open(f"{key}.npy") as fh:
                    if np.lib.format.read_magic(fh) == (1, 0):
                        shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
                    else:  # 2.0, or 3.0 (a UTF-8 header, ASCII for these arrays): a 4-byte length
                        shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
                    if dtype.hasobject:  # no sizes to compare: the run's loader refuses it, saying why
                        raise ValueError(f"{key}: an object array")
                    dims.append(int(math.prod(shape[1:])) if len(shape) > 1 else 1)
        return dims[0], dims[1]
    import h5py

    with h5py.File(path, "r") as f:
        obs, act = f["observations"].shape, f["actions"].shape
    return int(math.prod(obs[1:])) if len(obs) > 1 else 1, int(math.prod(act[1:])) if len(act) > 1 else 1
