"""The run-setting flags of ``a2pr train``, ``submit`` and ``up`` are generated from TrainConfig:
one flag per field, with its choices, bounds, default and doc (for submit and up, the learner's
``api_doc`` where a field has one)."""

from __future__ import annotations

import argparse
import dataclasses

import pytest

from a2pr_core.config import TrainConfig
from services.cli.main import build_parser
from services.cli.options import flag_name
from services.cli.runs import spec_from_args


def _subparser(name: str) -> argparse.ArgumentParser:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


def _flags(p: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {opt: a for a in p._actions for opt in a.option_strings}


@pytest.mark.parametrize(
    "command, fields",
    [
        ("train", dataclasses.fields(TrainConfig)),
        ("submit", TrainConfig.api_fields()),
        ("up", TrainConfig.api_fields()),
    ],
)
def test_one_flag_per_setting_with_its_metadata(command: str, fields) -> None:
    flags = _flags(_subparser(command))
    for f in fields:
        action = flags[flag_name(f.name)]
        # A request to a learner shows what the learner accepts (api_doc) where that is less.
        doc = f.metadata.get("api_doc", f.metadata["doc"]) if command != "train" else f.metadata["doc"]
        assert doc.split(" (")[0].replace("%", "%%")[:30] in action.help, (f.name, action.help)
        if "choices" in f.metadata:
            assert list(action.choices) == list(f.metadata["choices"])
        if "max" in f.metadata:
            assert f"<= {f.metadata['max']}" in action.help, (f.name, action.help)
    if command != "train":  # the training process's own settings are the learner's, not a run's
        assert "--threads" not in flags


def test_train_defaults_are_trainconfigs_and_submit_leaves_them_to_the_server() -> None:
    args = _subparser("train").parse_args([])
    for f in dataclasses.fields(TrainConfig):
        value = getattr(args, f.name)
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        assert (tuple(value) if isinstance(value, list) and f.name != "overrides" else value) == (
            default if f.name != "overrides" else []
        ), f.name
    spec = spec_from_args(
        _subparser("submit").parse_args(["--eval-every", "0", "--set", "w2=0.4", "--dataset-size", "500"])
    )
    assert spec.algorithm == "a2pr" and spec.steps == TrainConfig.steps and spec.eval_every == 0
    assert spec.dataset_size == 500 and dict(spec.overrides) == {"w2": 0.4}
    assert spec.mc_states is None and spec.seed is None  # absent from the request: TrainConfig's default applies
