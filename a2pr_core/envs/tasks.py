"""Task names, their Gymnasium environments and the D4RL reference scores.

A task is ``<env>-<kind>`` as in D4RL (``hopper-medium-replay``); a trailing D4RL version
suffix (``-v2``) is accepted and ignored. The environment is the Gymnasium MuJoCo v5
counterpart of the D4RL v2 environment. Reference scores are D4RL's (docs/algorithm.md section 5);
they were measured on v2 environments, so a dataset may carry its own and override them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import gymnasium as gym


@dataclass(frozen=True)
class EnvironmentSpec:
    """One environment family: its Gymnasium id and D4RL reference returns."""

    name: str
    env_id: str
    ref_min_score: float
    ref_max_score: float


ENVIRONMENTS: dict[str, EnvironmentSpec] = {
    "hopper": EnvironmentSpec("hopper", "Hopper-v5", -20.272305, 3234.3),
    "halfcheetah": EnvironmentSpec("halfcheetah", "HalfCheetah-v5", -280.178953, 12135.0),
    "walker2d": EnvironmentSpec("walker2d", "Walker2d-v5", 1.629008, 4592.3),
    "ant": EnvironmentSpec("ant", "Ant-v5", -325.6, 3879.7),
    # The multiple-target maze of the paper's low-quality experiments (a2pr's own env).
    # Reference scores measured over 100 episodes each (maze_data.maze_reference_scores):
    # uniform random actions return 0.0 (no goal reached in 200 steps), the noise-free
    # controller to the reward-4 goal returns 4.0.
    "maze": EnvironmentSpec("maze", "a2pr/MultiTargetMaze-v0", 0.0, 4.0),
}
# Maze tasks on another layout than the default's (the other maze-* tasks are dataset variants
# on the default layout): the same goals and rewards, so the same reference scores.
MAZE_LAYOUTS: dict[str, EnvironmentSpec] = {
    "maze-behind": EnvironmentSpec("maze", "a2pr/MultiTargetMazeBehind-v0", 0.0, 4.0),
}

# Dataset kinds a task may name. "mixed" is the paper's 99% random + 1% expert data.
DATASET_KINDS: tuple[str, ...] = (
    "random",
    "medium",
    "medium-replay",
    "medium-expert",
    "expert",
    "mixed",
)

_VERSION_SUFFIX = re.compile(r"-v\d+$")


@dataclass(frozen=True)
class TaskSpec:
    """A parsed task name."""

    name: str
    env: EnvironmentSpec
    kind: str

    @property
    def env_id(self) -> str:
        return self.env.env_id


def accepted_task_names() -> list[str]:
    names = [f"{env}-{kind}" for env in ENVIRONMENTS if env != "maze" for kind in DATASET_KINDS]
    return names + ["maze"]


def parse_task(name: str) -> TaskSpec:
    """Parse ``hopper-medium-replay`` (or ``hopper-medium-replay-v2``) into a TaskSpec.

    Raises ValueError naming the accepted environments and dataset kinds.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"task: expected a task name such as 'hopper-medium-replay', got {name!r}")
    base = _VERSION_SUFFIX.sub("", name.strip().lower())
    if base == "maze" or base.startswith("maze-"):
        kind = base[len("maze-") :] if base.startswith("maze-") else "maze"
        return TaskSpec(name=base, env=MAZE_LAYOUTS.get(base, ENVIRONMENTS["maze"]), kind=kind)
    env_name, _, kind = base.partition("-")
    if env_name not in ENVIRONMENTS or kind not in DATASET_KINDS:
        raise ValueError(
            f"task: unknown task {name!r}; expected '<env>-<kind>' with env one of "
            f"{sorted(e for e in ENVIRONMENTS if e != 'maze')} and kind one of {list(DATASET_KINDS)}, "
            f"or 'maze'"
        )
    return TaskSpec(name=base, env=ENVIRONMENTS[env_name], kind=kind)


def normalized_score(
    episode_return: float,
    ref_min_score: float,
    ref_max_score: float,
) -> float:
    """D4RL normalized score: ``100 * (return - ref_min) / (ref_max - ref_min)``."""
    if ref_max_score == ref_min_score:
        raise ValueError(f"reference scores must differ, got ref_min_score == ref_max_score == {ref_min_score}")
    return 100.0 * (episode_return - ref_min_score) / (ref_max_score - ref_min_score)


def action_box(env_id: str) -> gym.spaces.Box:
    """The (continuous, ``Box``) action space of an environment; any other kind is an error."""
    space = make_env(env_id).action_space
    if not isinstance(space, gym.spaces.Box):
        raise ValueError(f"{env_id}: expected a continuous (Box) action space, got {space}")
    return space


def make_env(env_id: str, **kwargs: Any) -> gym.Env:
    """Create a Gymnasium environment, registering a2pr's own environments first."""
    if env_id.startswith("a2pr/"):
        import a2pr_core.envs.registration  # noqa: F401  (registers a2pr/* ids)
    return gym.make(env_id, **kwargs)
