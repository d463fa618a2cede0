"""The console's run schema is TrainConfig's: the same fields, defaults and bounds, each a field of
the proto's TrainingSpec, and each task's preset is what the learner resolves for it."""

from __future__ import annotations

import dataclasses

from a2pr.v1 import telemetry_pb2
from a2pr_core.config import ALGORITHMS, TrainConfig, config_to_dict, resolve_algo_config
from services.learner.console.schema import SPEC_NAMES, run_schema


def test_the_form_has_every_api_field_of_train_config_with_its_default_and_bounds() -> None:
    schema = run_schema()
    by_name = {f["name"]: f for f in schema["fields"]}
    spec_fields = set(telemetry_pb2.TrainingSpec.DESCRIPTOR.fields_by_name)
    assert set(by_name) <= spec_fields
    api = {f.name: f for f in TrainConfig.api_fields() if f.name != "overrides"}  # overrides: the hyperparameters
    assert set(by_name) == {SPEC_NAMES.get(n, n) for n in api} | {"evaluate_in_learner"}
    steps = by_name["steps"]
    assert (steps["default"], steps["positive"], steps["max"]) == (1_000_000, True, 100_000_000)
    assert by_name["algorithm"]["choices"] == list(ALGORITHMS)
    assert by_name["noise_sigmas"] == {
        "name": "noise_sigmas",
        "type": "number_list",
        "default": [],
        "doc": api["noise_sigmas"].metadata["doc"],
        "min": 0.0,
        "max_items": 32,
    }
    assert by_name["dataset"]["doc"] == api["dataset"].metadata["api_doc"]  # what the learner accepts


def test_presets_are_the_learners_resolution_of_each_task() -> None:
    schema = run_schema()
    assert schema["presets"]["a2pr"]["hopper-random"]["w2"] == 1.5  # the paper's table, through the learner's code
    for algo in ALGORITHMS:
        names = {f["name"] for f in schema["algorithms"][algo]}
        for task in ("maze", "hopper-medium-replay"):
            preset = schema["presets"][algo][task]
            assert preset == config_to_dict(resolve_algo_config(algo, task))
            assert names <= set(preset)
    assert {f.name for f in dataclasses.fields(TrainConfig)} >= {"algo", "task", "overrides"}
