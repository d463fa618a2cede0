"""The command line documents itself and agrees with the API: every argument of every real
parser has help; the few hidden spellings are old aliases that still parse; what a dataset may
be on a learner is one sentence shown by ``submit``/``up --help``, the proto comment and the
learner's error; ``a2pr data push`` checks a file and puts it where a learner reads it."""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import re
import stat
from collections.abc import Iterator
from pathlib import Path

import pytest

from a2pr_core.config import API_DATASET_NAMES
from services.cli.main import build_parser, main

REPO = Path(__file__).resolve().parents[2]
# Hidden on purpose: earlier spellings kept so old scripts run (command, option, what it means now).
HIDDEN_ALIASES = {
    ("a2pr eval", "--noise-sigma"): "--noise-sigmas",
    ("a2pr runs export", "--csv"): "--format csv",
}


def walk(parser: argparse.ArgumentParser, path: str = "a2pr") -> Iterator[tuple[str, argparse.Action]]:
    """Every (command path, argument) of ``parser`` and its sub-commands, recursively."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from walk(sub, f"{path} {name}")
        elif not isinstance(action, argparse._HelpAction):
            yield path, action


def test_every_argument_of_every_command_has_help() -> None:
    missing, hidden = [], set()
    for path, action in walk(build_parser()):
        name = action.option_strings[0] if action.option_strings else action.dest
        if action.help == argparse.SUPPRESS:
            hidden.add((path, name))
        elif not (action.help or "").strip():
            missing.append(f"{path} {name}")
    assert not missing, f"arguments without help: {missing}"
    assert hidden == set(HIDDEN_ALIASES), hidden ^ set(HIDDEN_ALIASES)


def test_no_command_spells_a_flag_in_the_singular_where_another_uses_the_plural_for_it() -> None:
    """A flag and its plural exist together only where they mean different things."""
    both_meanings = {"--seed", "--task", "--dataset-size", "--trainer", "--batch-size", "--name"}  # one vs a list
    flags = {o for path, a in walk(build_parser()) for o in a.option_strings if (path, o) not in HIDDEN_ALIASES}
    singular = {f for f in flags if f + "s" in flags} - both_meanings
    assert not singular, singular


def test_eval_takes_noise_sigmas_and_the_old_spelling() -> None:
    eval_parser = build_parser()
    assert eval_parser.parse_args(["eval", "c.a2pr", "--noise-sigmas", "0.1,1"]).noise_sigmas == [0.1, 1.0]
    assert eval_parser.parse_args(["eval", "c.a2pr", "--noise-sigma", "0.5"]).noise_sigmas == [0.5]
    assert eval_parser.parse_args(["eval", "c.a2pr"]).noise_sigmas == []


def _help(*command: str) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        main([*command, "--help"])
    return " ".join(out.getvalue().split())


def _proto_comment(field: str) -> str:
    from tests.proto.test_spec_drift import _comments

    return " ".join(_comments()[field].split())


@pytest.mark.parametrize("command", ["submit", "up"])
def test_the_dataset_sentence_is_the_same_in_help_proto_and_error(command: str, tmp_path: Path) -> None:
    from services.learner.handler import InvalidArgument, LearnerHandler
    from services.records import TrainingSpec

    assert API_DATASET_NAMES in _help(command)
    assert API_DATASET_NAMES in _proto_comment("dataset")
    handler = LearnerHandler(tmp_path / "root", data_dir=tmp_path, make_missing_datasets=False)
    try:
        for bad in ("minari:D4RL/door/human-v2", "../x.hdf5", "/etc/passwd"):
            with pytest.raises(InvalidArgument) as err:
                handler.validate_spec(TrainingSpec(algorithm="a2pr", task="hopper-random", dataset=bad, steps=10))
            assert f"expected {API_DATASET_NAMES}, got" in str(err.value)
    finally:
        handler.close()
    # a2pr train reads files anywhere and Minari ids: its help says so, not the learner's rule.
    train = _help("train")
    assert "minari:<dataset-id>" in train and API_DATASET_NAMES not in train


# --------------------------------------------------------------------------- a2pr data push


@pytest.fixture
def dataset_file(data_dir: Path) -> Path:
    return data_dir / "tiny-hopper.hdf5"


def test_push_copies_a_checked_file_into_a_data_directory(dataset_file: Path, tmp_path: Path, capsys) -> None:
    target = tmp_path / "learner-data"
    assert main(["data", "push", str(dataset_file), "--name", "mine", "--data-dir", str(target)]) == 0
    assert (target / "mine.hdf5").read_bytes() == dataset_file.read_bytes()
    assert sorted(p.name for p in target.iterdir()) == ["mine.hdf5"]  # no partial file left
    assert "a2pr submit --task TASK --dataset mine.hdf5" in capsys.readouterr().out


def test_push_refuses_a_bad_file_and_a_name_no_learner_accepts(tmp_path: Path, dataset_file: Path, capsys) -> None:
    broken = tmp_path / "broken.hdf5"
    broken.write_bytes(b"not hdf5")
    assert main(["data", "push", str(broken), "--data-dir", str(tmp_path / "d")]) == 2
    assert "broken.hdf5" in capsys.readouterr().err
    assert main(["data", "push", str(dataset_file), "--name", "a/b", "--data-dir", str(tmp_path / "d")]) == 2
    assert f"expected {API_DATASET_NAMES}" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_push_without_data_dir_copies_into_the_compose_learner(dataset_file: Path, tmp_path: Path, monkeypatch) -> None:
    """``docker compose cp FILE learner:/data/datasets/NAME``: the learner's --data-dir in docker-compose.yml."""
    from tests.deploy.stack import command_of, load_compose

    learner = command_of(load_compose()["services"]["learner"])
    assert "--data-dir=/data/datasets" in learner
    log = tmp_path / "docker.log"
    docker = tmp_path / "bin" / "docker"
    docker.parent.mkdir()
    docker.write_text(f'#!/bin/sh\necho "$@" > {log}\n')
    docker.chmod(docker.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setenv("PATH", f"{docker.parent}{os.pathsep}{os.environ['PATH']}")
    compose = REPO / "docker-compose.yml"
    assert main(["data", "push", str(dataset_file), "--compose-file", str(compose)]) == 0
    assert log.read_text().split() == [
        "compose",
        "-f",
        str(compose),
        "cp",
        str(dataset_file),
        "learner:/data/datasets/tiny-hopper.hdf5",
    ]


def test_eval_reports_each_noise_sigma(tmp_path: Path, capsys) -> None:
    """A 20-step run's checkpoint, evaluated clean and with two sigmas (tiny episodes)."""
    from a2pr_core.config import TrainConfig
    from a2pr_core.data import load_dataset
    from a2pr_core.training import Trainer

    config = TrainConfig(
        algo="td3bc", task="maze", steps=20, eval_every=0, eval_episodes=0, mc_states=0, checkpoint_every=20
    )
    result = Trainer(config, load_dataset("maze", data_dir=tmp_path, size=2000), tmp_path / "run").run()
    argv = ["eval", str(result.checkpoint), "--episodes", "1", "--noise-sigmas", "0.1,1", "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["step"] == 20 and "normalized_score" in out
    assert [n["noise_sigma"] for n in out["noisy"]] == [0.1, 1.0]
    assert all(re.fullmatch(r"-?[0-9.]+", str(n["normalized_score"])) for n in out["noisy"])
