"""Offline datasets: loading (D4RL HDF5, .npz, Minari, factory names), validation,
normalization and sampling. ``a2pr_core.data.factory`` makes a2pr's own D4RL-style datasets."""

from a2pr_core.data.dataset import (
    Batch,
    Dataset,
    DatasetError,
    DatasetNotFound,
    ObservationNormalizer,
    TransitionBuffer,
    validate_arrays,
)
from a2pr_core.data.loaders import load_dataset, load_dataset_file, load_minari

__all__ = [
    "Batch",
    "Dataset",
    "DatasetError",
    "DatasetNotFound",
    "ObservationNormalizer",
    "TransitionBuffer",
    "load_dataset",
    "load_dataset_file",
    "load_minari",
    "validate_arrays",
]
