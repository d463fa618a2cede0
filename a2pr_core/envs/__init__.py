"""Tasks (dataset names) and the Gymnasium environments they are evaluated on."""

from a2pr_core.envs.tasks import (
    DATASET_KINDS,
    ENVIRONMENTS,
    TaskSpec,
    make_env,
    normalized_score,
    parse_task,
)

__all__ = ["DATASET_KINDS", "ENVIRONMENTS", "TaskSpec", "make_env", "normalized_score", "parse_task"]
