"""The run schema the console's start form is built from: ``TrainConfig``'s API fields (doc,
bounds, choices, defaults), the algorithms' hyperparameters and each task's preset.

One source: the same field metadata that generates the CLI flags (``services.cli.options``) and
that the learner validates a spec against; nothing here restates a bound or a default.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any

from a2pr_core.config import ALGO_CONFIGS, ALGORITHMS, TrainConfig, config_to_dict, resolve_algo_config
from a2pr_core.envs.tasks import accepted_task_names

#: TrainConfig field -> TrainingSpec field, where the names differ.
SPEC_NAMES = {"algo": "algorithm"}
#: Constraint keys of a field's metadata the form applies (the learner checks them all again).
_CONSTRAINTS = ("positive", "min", "max", "max_items", "max_length", "choices")


def _kind(annotation: Any) -> str:
    origin = typing.get_origin(annotation)
    if origin is tuple:
        return "number_list"
    if origin is dict:
        return "object"
    return {int: "integer", float: "number", bool: "boolean", str: "string"}.get(annotation, "string")


def _field(f: dataclasses.Field[Any], hints: dict[str, Any]) -> dict[str, Any]:
    meta = f.metadata
    if f.default is not dataclasses.MISSING:
        default: Any = f.default
    else:
        assert f.default_factory is not dataclasses.MISSING, f.name  # every config field has a default
        default = f.default_factory()
    out: dict[str, Any] = {
        "name": SPEC_NAMES.get(f.name, f.name),
        "type": _kind(hints[f.name]),
        "default": list(default) if isinstance(default, tuple) else default,
        "doc": meta.get("api_doc", meta.get("doc", "")),
    }
    out.update({key: (list(meta[key]) if key == "choices" else meta[key]) for key in _CONSTRAINTS if key in meta})
    return out


def run_schema() -> dict[str, Any]:
    """The JSON the console's form reads: ``fields`` (TrainingSpec's, from TrainConfig plus
    ``evaluate_in_learner``), ``algorithms`` (each one's hyperparameters), ``tasks`` and
    ``presets`` (``presets[algorithm][task]``: the hyperparameters a run on that task starts from)."""
    hints = typing.get_type_hints(TrainConfig)
    fields = [_field(f, hints) for f in TrainConfig.api_fields() if f.name != "overrides"]
    fields.append(
        {
            "name": "evaluate_in_learner",
            "type": "boolean",
            "default": False,
            "doc": "Evaluate in the learner (no Ray evaluator follows the run).",
        }
    )
    tasks = accepted_task_names()
    algorithms: dict[str, Any] = {}
    presets: dict[str, dict[str, Any]] = {}
    for algo in ALGORITHMS:
        cls: Any = ALGO_CONFIGS[algo]  # a dataclass (each config is one)
        algo_hints = typing.get_type_hints(cls)
        algorithms[algo] = [
            _field(f, algo_hints) for f in dataclasses.fields(cls) if _kind(algo_hints[f.name]) != "object"
        ]
        presets[algo] = {task: config_to_dict(resolve_algo_config(algo, task)) for task in tasks}
    return {"fields": fields, "algorithms": algorithms, "tasks": tasks, "presets": presets}
