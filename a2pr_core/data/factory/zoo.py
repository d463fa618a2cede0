"""The behaviour-policy zoo as shipped: each environment's manifest and safetensors actors in
``a2pr_core/data/factory/zoo/<env>/``, read without SB3 or pickle, each file checked against the
sha256 its manifest records. The dataset catalog takes its behaviour policies from here (the
expert and medium actors, the medium-replay chain and its recorded replay); ``zoo_training``
trains and ships them (``a2pr zoo train``, ``a2pr zoo finalize``).
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import numpy as np

from a2pr_core.data.factory.lean_sac import (
    rebuild_replay,
)
from a2pr_core.data.factory.policies import SACPolicy, UniformPolicy, load_sac_actor
from a2pr_core.data.paths import atomic_path
from a2pr_core.envs.tasks import ENVIRONMENTS, action_box

logger = logging.getLogger(__name__)

ZOO_ROOT = Path(__file__).resolve().parent / "zoo"
ZOO_ENVS = ("hopper", "halfcheetah", "walker2d", "ant")
MANIFEST_VERSION = 1
REPLAY_FILE = "replay_to_medium.npz"


class ZooPolicyMissing(ValueError):
    """A dataset needs a zoo policy that has not been trained (or shipped) yet."""


def train_command(env: str) -> str:
    return f"a2pr zoo train {env}"


def check_env(env: str) -> str:
    if env not in ZOO_ENVS:
        raise ValueError(f"env: unknown zoo environment {env!r}; expected one of {list(ZOO_ENVS)}")
    return ENVIRONMENTS[env].env_id


def sha256_file(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_json(path: Path, payload: dict) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(payload, indent=2, sort_keys=False) + "\n")


def load_manifest(env: str, root: Path | None = None) -> dict:
    """The shipped manifest of ``env``; ZooPolicyMissing (with the command to train it) if none."""
    check_env(env)
    path = (root or ZOO_ROOT) / env / "manifest.json"
    if not path.exists():
        raise ZooPolicyMissing(
            f"{env}: no zoo policy trained yet ({path} is missing); train one with "
            f"`{train_command(env)}` (about 30 min of one CPU core for 150k steps)"
        )
    return json.loads(path.read_text())


def zoo_policy(env: str, level: str, *, stochastic: bool, root: Path | None = None) -> SACPolicy:
    """The ``expert`` or ``medium`` actor of ``env``, checked against the manifest's hash."""
    if level not in ("expert", "medium"):
        raise ValueError(f"level: expected 'expert' or 'medium', got {level!r}")
    manifest = load_manifest(env, root)
    return _policy_file(env, manifest, manifest[level]["file"], stochastic, root)


def _policy_file(env: str, manifest: dict, name: str, stochastic: bool, root: Path | None) -> SACPolicy:
    path = (root or ZOO_ROOT) / env / name
    if not path.exists():
        raise ZooPolicyMissing(f"{env}: zoo file {path} is missing; retrain with `{train_command(env)}`")
    digest = sha256_file(path)
    if digest != manifest["sha256"].get(name):
        raise ValueError(f"{path}: sha256 {digest} does not match the manifest; retrain or restore it")
    space = action_box(manifest["env_id"])
    return SACPolicy(
        load_sac_actor(path),
        np.asarray(space.low, np.float64),
        np.asarray(space.high, np.float64),
        stochastic=stochastic,
    )


def replay_chain(env: str, root: Path | None = None) -> list[tuple[str, UniformPolicy | SACPolicy]]:
    """The medium-replay chain: ``("random", uniform)`` then each snapshot up to medium (stochastic)."""
    manifest = load_manifest(env, root)
    space = action_box(manifest["env_id"])
    chain: list[tuple[str, UniformPolicy | SACPolicy]] = [
        ("random", UniformPolicy(np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)))
    ]
    for name in manifest["medium_replay_chain"]["files"]:
        chain.append((name, _policy_file(env, manifest, name, True, root)))
    return chain


def medium_replay(env: str, root: Path | None = None) -> dict[str, np.ndarray] | None:
    """The literal medium-replay rows of a lean zoo, rebuilt through MuJoCo (D4RL's fields, plus
    ``infos/qpos``/``infos/qvel``); None for an SB3 zoo (it has the snapshot chain instead)."""
    manifest = load_manifest(env, root)
    if "medium_replay" not in manifest:
        return None
    name = manifest["medium_replay"]["file"]
    path = (root or ZOO_ROOT) / env / name
    if not path.exists():
        raise ZooPolicyMissing(f"{env}: zoo file {path} is missing; retrain with `{train_command(env)}`")
    digest = sha256_file(path)
    if digest != manifest["sha256"].get(name):
        raise ValueError(f"{path}: sha256 {digest} does not match the manifest; retrain or restore it")
    with np.load(path) as z:
        record = {k: z[k] for k in ("actions", "episode_starts", "reset_seeds")}
    return rebuild_replay(manifest["env_id"], record["actions"], record["episode_starts"], record["reset_seeds"])


def list_zoo(root: Path | None = None) -> list[dict]:
    """One summary row per zoo environment (trained or not)."""
    rows = []
    for env in ZOO_ENVS:
        try:
            m = load_manifest(env, root)
        except ZooPolicyMissing:
            rows.append({"env": env, "trained": False, "command": train_command(env)})
            continue
        rows.append(
            {
                "env": env,
                "trained": True,
                "steps": m["trained_steps"],
                "expert": m["expert"],
                "medium": m["medium"],
                "random": m["random"],
                "chain": len(m.get("medium_replay_chain", {}).get("files", [])),
                "replay_rows": m.get("medium_replay", {}).get("rows"),
            }
        )
    return rows
