"""Checkpoints: one safetensors file holding everything.

A checkpoint alone suffices to evaluate a policy and its value estimates (actor, critics, V,
VAE, resolved configs, observation normalizer, step, format version) and to resume training
(optimizer moments, RNG state, target networks). Loading never unpickles: tensors come from
safetensors, everything else from JSON in the safetensors header, and a SHA-256 digest over
both rejects a tampered or truncated file.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import struct
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from a2pr_core import __version__
from a2pr_core.algos import Algorithm, build_algorithm
from a2pr_core.config import TrainConfig, algo_config_from_dict, config_to_dict
from a2pr_core.data.dataset import ObservationNormalizer
from a2pr_core.data.paths import atomic_path
from a2pr_core.policy import Policy

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
SUFFIX = ".a2pr"
_MAX_HEADER = 64 * 1024 * 1024


class CheckpointError(ValueError):
    """A checkpoint file or byte string is corrupt, tampered with, or not a checkpoint."""


def _digest(tensors: dict[str, torch.Tensor], meta_json: str) -> str:
    h = hashlib.sha256()
    h.update(meta_json.encode())
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


@dataclass
class Checkpoint:
    """A loaded checkpoint."""

    step: int
    algo: str
    task: str
    env_id: str
    train_config: dict[str, Any]
    algo_config: dict[str, Any]
    normalizer: ObservationNormalizer
    obs_dim: int
    act_dim: int
    max_action: float
    ref_min_score: float
    ref_max_score: float
    format_version: int
    algorithm: Algorithm
    meta: dict[str, Any]

    @property
    def policy(self) -> Policy:
        return Policy(
            self.algorithm.actor,
            self.algorithm.networks.get("critic"),
            self.normalizer,
            self.algorithm.device,
            self.algorithm.reward_scale,
        )

    @property
    def gamma(self) -> float:
        return float(self.algo_config.get("gamma", 0.99))


def checkpoint_bytes(
    algorithm: Algorithm,
    *,
    step: int,
    train_config: TrainConfig,
    normalizer: ObservationNormalizer,
    env_id: str,
    ref_min_score: float,
    ref_max_score: float,
    extra: dict[str, Any] | None = None,
) -> bytes:
    """Serialize a full checkpoint to bytes."""
    tensors, train_meta = algorithm.train_state()
    tensors = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
    tensors["normalizer.mean"] = torch.as_tensor(normalizer.mean)
    tensors["normalizer.std"] = torch.as_tensor(normalizer.std)
    meta = {
        "format_version": FORMAT_VERSION,
        "a2pr_version": __version__,
        "created_unix": time.time(),
        "step": int(step),
        "algo": algorithm.name,
        "task": train_config.task,
        "env_id": env_id,
        "train_config": config_to_dict(train_config),
        "algo_config": config_to_dict(algorithm.config),
        "obs_dim": algorithm.obs_dim,
        "act_dim": algorithm.act_dim,
        "max_action": algorithm.max_action,
        "normalizer_eps": normalizer.eps,
        "ref_min_score": float(ref_min_score),
        "ref_max_score": float(ref_max_score),
        "seed": algorithm.seed,
        "train_state": train_meta,
        "extra": extra or {},
    }
    meta_json = json.dumps(meta, sort_keys=True)
    return st_save(tensors, metadata={"a2pr": meta_json, "sha256": _digest(tensors, meta_json)})


def save_checkpoint(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write checkpoint bytes atomically (temporary name, fsync, rename)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return path


def _header_metadata(buf: bytes, name: str) -> dict[str, str]:
    """The safetensors header's metadata; every error names the file (``name``)."""
    if len(buf) < 8:
        raise CheckpointError(
            f"{name}: not a checkpoint: {len(buf)} bytes, fewer than the 8 of a safetensors header size"
        )
    (n,) = struct.unpack("<Q", buf[:8])
    if n > _MAX_HEADER or 8 + n > len(buf):
        raise CheckpointError(f"{name}: not a checkpoint or truncated: header of {n} bytes in a {len(buf)}-byte file")
    try:
        header = json.loads(buf[8 : 8 + n])
    except ValueError as exc:
        raise CheckpointError(f"{name}: not a checkpoint: header is not JSON ({exc})") from None
    meta = header.get("__metadata__") if isinstance(header, dict) else None
    if not isinstance(meta, dict) or "a2pr" not in meta:
        raise CheckpointError(f"{name}: not an a2pr checkpoint: no 'a2pr' metadata in the safetensors header")
    return meta


def read_checkpoint_meta(source: str | os.PathLike[str] | bytes) -> dict[str, Any]:
    """The JSON metadata of a checkpoint (step, configs, ...) without loading tensors."""
    name = "<bytes>" if isinstance(source, bytes) else str(source)
    buf = source if isinstance(source, bytes) else Path(source).read_bytes()
    try:
        return json.loads(_header_metadata(buf, name)["a2pr"])
    except CheckpointError:
        raise
    except ValueError as exc:
        raise CheckpointError(f"{name}: checkpoint metadata is not valid JSON ({exc})") from None


def load_checkpoint(source: str | os.PathLike[str] | bytes, device: str | torch.device = "cpu") -> Checkpoint:
    """Load and verify a checkpoint from a path or bytes. Raises CheckpointError."""
    if isinstance(source, bytes):
        buf, name = source, "<bytes>"
    else:
        name = str(source)
        try:
            buf = Path(source).read_bytes()
        except OSError as exc:
            raise CheckpointError(f"{name}: cannot read checkpoint ({exc})") from None
    meta_raw = _header_metadata(buf, name)
    try:
        tensors = st_load(buf)
    except Exception as exc:  # safetensors raises its own error type for malformed files
        raise CheckpointError(f"{name}: corrupt checkpoint ({exc})") from None
    if _digest(tensors, meta_raw["a2pr"]) != meta_raw.get("sha256"):
        raise CheckpointError(f"{name}: checksum mismatch: the checkpoint was modified or is corrupt")
    try:
        meta = json.loads(meta_raw["a2pr"])
        if not isinstance(meta, dict):
            raise ValueError(f"expected a JSON object, got {type(meta).__name__}")
        version = int(meta.get("format_version", 0))
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{name}: checkpoint metadata is not valid ({exc})") from None
    if version != FORMAT_VERSION:
        log.warning("%s: checkpoint format version %s, this a2pr reads version %s", name, version, FORMAT_VERSION)
    try:
        algo_cfg = algo_config_from_dict(meta["algo"], meta["algo_config"])
        algorithm = build_algorithm(
            meta["algo"],
            algo_cfg,
            int(meta["obs_dim"]),
            int(meta["act_dim"]),
            float(meta["max_action"]),
            torch.device(device),
            int(meta.get("seed", 0)),
        )
        tensors = {k: v.to(algorithm.device) for k, v in tensors.items()}
        _check_network_shapes(algorithm, tensors)
        algorithm.load_train_state(
            {k: (v.cpu() if k == "rng.generator" else v) for k, v in tensors.items()}, meta["train_state"]
        )
        _check_optimizer_shapes(algorithm)
        normalizer = ObservationNormalizer(
            tensors["normalizer.mean"].cpu().numpy().astype(np.float32),
            tensors["normalizer.std"].cpu().numpy().astype(np.float32),
            float(meta["normalizer_eps"]),
        )
    except (KeyError, ValueError, RuntimeError, TypeError) as exc:
        raise CheckpointError(f"{name}: inconsistent checkpoint ({type(exc).__name__}: {exc})") from None
    return Checkpoint(
        step=int(meta["step"]),
        algo=meta["algo"],
        task=meta["task"],
        env_id=meta["env_id"],
        train_config=meta["train_config"],
        algo_config=meta["algo_config"],
        normalizer=normalizer,
        obs_dim=int(meta["obs_dim"]),
        act_dim=int(meta["act_dim"]),
        max_action=float(meta["max_action"]),
        ref_min_score=float(meta["ref_min_score"]),
        ref_max_score=float(meta["ref_max_score"]),
        format_version=version,
        algorithm=algorithm,
        meta=meta,
    )


def _check_network_shapes(algorithm: Algorithm, tensors: dict[str, torch.Tensor]) -> None:
    """Every network tensor of ``algorithm`` present with its shape, and a normalizer of
    ``obs_dim``: a re-signed file with other shapes is refused instead of half-loaded."""
    fresh, _ = algorithm.train_state()
    for key, t in fresh.items():
        if key.startswith("net.") and (key not in tensors or tuple(tensors[key].shape) != tuple(t.shape)):
            got = tuple(tensors[key].shape) if key in tensors else "no tensor"
            raise ValueError(f"tensor {key!r}: expected shape {tuple(t.shape)}, got {got}")
    for key in ("normalizer.mean", "normalizer.std"):
        if key not in tensors or tuple(tensors[key].shape) != (algorithm.obs_dim,):
            got = tuple(tensors[key].shape) if key in tensors else "no tensor"
            raise ValueError(f"tensor {key!r}: expected shape ({algorithm.obs_dim},), got {got}")


def _check_optimizer_shapes(algorithm: Algorithm) -> None:
    """Optimizer moments shaped like their parameters (``load_state_dict`` does not check)."""
    for opt_name, opt in algorithm.optimizers.items():
        for group in opt.param_groups:
            for p in group["params"]:
                for key, v in opt.state.get(p, {}).items():
                    if torch.is_tensor(v) and v.ndim and tuple(v.shape) != tuple(p.shape):
                        raise ValueError(
                            f"optimizer {opt_name!r} state {key!r}: "
                            f"expected shape {tuple(p.shape)}, got {tuple(v.shape)}"
                        )


def checkpoint_path(directory: Path, step: int) -> Path:
    return Path(directory) / f"step_{step:08d}{SUFFIX}"


def list_checkpoints(directory: Path) -> list[tuple[int, Path]]:
    """(step, path) of the checkpoints in ``directory``, oldest first."""
    out = []
    for p in Path(directory).glob(f"step_*{SUFFIX}"):
        try:
            out.append((int(p.stem.split("_", 1)[1]), p))
        except ValueError:
            continue
    return sorted(out)
