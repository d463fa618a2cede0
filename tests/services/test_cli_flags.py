"""The run-setting flags of ``a2pr train``, ``submit`` and ``up`` are generated from TrainConfig:
one flag per field, with its choices, bounds, default and doc (for submit and up, the learner's
``api_doc`` where a field has one); a flag several commands share is defined once, in
services.cli.options, and so has one default and one help."""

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


def _every_flag() -> dict[str, dict[str, argparse.Action]]:
    """option -> {command path: its action}, over every command and sub-command."""
    out: dict[str, dict[str, argparse.Action]] = {}

    def walk(p: argparse.ArgumentParser, path: str) -> None:
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sub in a.choices.items():
                    walk(sub, f"{path} {name}")
            for opt in a.option_strings:
                out.setdefault(opt, {})[path] = a

    walk(build_parser(), "a2pr")
    return out


@pytest.mark.parametrize(
    "flag, commands",
    [
        ("--learner", {"submit", "watch", "runs list", "runs show", "runs evals", "runs stop", "evaluator"}),
        ("--ray-address", {"up", "evaluator"}),
        ("--no-progress", {"train", "data make", "zoo train", "zoo rebuild"}),
        ("--tls-ca", {"submit", "watch", "runs list", "runs show", "runs evals", "runs stop"}),
    ],
)
def test_a_shared_flag_has_one_definition(flag: str, commands: set[str]) -> None:
    """services.cli.options defines it once: the same default and help wherever it appears."""
    actions = {path.removeprefix("a2pr "): a for path, a in _every_flag()[flag].items()}
    assert commands <= set(actions), set(actions)
    if flag == "--ray-address":  # one text; each command says what it does without a cluster
        from services.cli.options import RAY_ADDRESS_HELP

        assert all(a.help.startswith(RAY_ADDRESS_HELP + "; default: ") for a in actions.values())
        actions = {k: a for k, a in actions.items() if k in commands}
    assert len({(a.dest, repr(a.default), a.help) for a in actions.values()}) == 1, flag


def test_run_settings_outside_a_run_are_trainconfigs() -> None:
    """--device, --threads and --matmul-precision of eval, the learner and bench train are the
    TrainConfig fields a2pr train has: same doc, default and choices."""
    flags = _every_flag()
    for flag, command in [
        ("--device", "eval"),
        ("--device", "learner serve"),
        ("--device", "bench train"),
        ("--threads", "bench train"),
        ("--matmul-precision", "learner serve"),
        ("--matmul-precision", "bench train"),
    ]:
        train, other = flags[flag]["a2pr train"], flags[flag][f"a2pr {command}"]
        assert other.default == train.default and other.choices == train.choices, (flag, command)
        assert other.help.split(". ")[0] == train.help.split(". ")[0], (flag, command)
