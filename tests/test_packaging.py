"""The installable package holds every module, the generated API and the zoo weights; the core
installs and trains without the extras, which say how to install them when missing."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _declared() -> tuple[set[str], dict[str, str]]:
    cfg = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    return set(cfg["packages"]), cfg.get("package-dir", {})


def test_every_package_in_the_tree_is_declared():
    declared, package_dir = _declared()
    found = set()
    for root in ("a2pr_core", "services"):
        for init in (REPO / root).rglob("__init__.py"):
            found.add(".".join(init.parent.relative_to(REPO).parts))
    for name, directory in package_dir.items():
        for init in (REPO / directory).rglob("__init__.py"):
            found.add(".".join((name, *init.parent.relative_to(REPO / directory).parts)))
    assert found == declared


def build_wheel(out_dir: Path) -> Path:
    """``pip wheel`` of the checkout (no dependencies, no build isolation) into ``out_dir``."""
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(out_dir),
            str(REPO),
        ],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (wheel,) = out_dir.glob("a2pr-*.whl")
    return wheel


def test_wheel_contains_api_and_zoo(tmp_path):
    wheel = build_wheel(tmp_path)
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"a2pr/v1/learner_pb2.py", "a2pr/v1/learner_pb2_grpc.py", "a2pr/v1/learner.proto"} <= names
    assert not any(n.startswith("proto/") for n in names)  # never shadow proto-plus's package
    zoo = {n for n in names if n.startswith("a2pr_core/data/factory/zoo/")}
    shipped = {  # every file the tree ships in the zoo (manifests, actors, medium-replay records)
        p.relative_to(REPO).as_posix() for p in (REPO / "a2pr_core/data/factory/zoo").glob("*/*") if p.is_file()
    }
    assert shipped and shipped <= zoo, sorted(shipped - zoo)
    assert "services/cli/main.py" in names


def _extras() -> dict[str, list[str]]:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]


def test_extras_match_the_modules_the_code_checks_for():
    """Each extra of a2pr_core.extras is one of pyproject's, and ``all`` holds every one of them."""
    from a2pr_core.extras import EXTRAS

    extras = _extras()
    assert set(EXTRAS) <= set(extras)
    assert extras["all"] == [f"a2pr[{','.join(sorted(EXTRAS, key=list(extras).index))}]"]
    core = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    names = {re.split(r"[\[=<>]", d)[0] for d in core}
    assert names == {"torch", "numpy", "gymnasium", "mujoco", "h5py", "safetensors", "tqdm"}


def test_service_commands_table_matches_what_the_modules_register():
    import argparse
    import importlib

    from services.cli.main import COMMAND_MODULES, SERVICE_COMMANDS

    assert set(SERVICE_COMMANDS) <= set(COMMAND_MODULES)
    for name, commands in SERVICE_COMMANDS.items():
        sub = argparse.ArgumentParser().add_subparsers()
        importlib.import_module(name).register(sub)
        assert tuple(sub.choices) == commands, name


def test_require_names_the_install_line_of_a_missing_extra(monkeypatch):
    from a2pr_core import extras

    monkeypatch.setitem(extras.EXTRAS, "zoo", ("stable_baselines3", "a2pr_no_such_module.sub"))
    with pytest.raises(
        extras.MissingExtraError,
        match=re.escape(
            "training needs a2pr's optional 'zoo' dependencies (a2pr_no_such_module.sub not installed): "
            "pip install 'a2pr[zoo]'"
        ),
    ):
        extras.require("zoo", "training")
    with pytest.raises(ValueError, match="extra: expected one of"):
        extras.require("gpu")


CORE_ONLY = r"""
import importlib, json, sys
from a2pr_core.config import TrainConfig
from a2pr_core.data import load_dataset
from a2pr_core.training import Trainer
from a2pr_core.extras import MissingExtraError

present = [m for m in ("grpc", "ray", "mcap", "prometheus_client", "google.protobuf", "stable_baselines3",
                      "matplotlib", "rliable", "minari")
          if importlib.util.find_spec(m.split(".")[0]) is not None]
dataset = load_dataset("maze", size=2000)
result = Trainer(TrainConfig(algo="a2pr", task="maze", steps=20, eval_every=0, eval_episodes=1, mc_states=0,
                             checkpoint_every=20, log_every=10), dataset, sys.argv[1]).run()
errors = {}
for module in ("services.learner", "services.evaluator", "services.telemetry", "a2pr.v1"):
    try:
        importlib.import_module(module)
    except MissingExtraError as exc:
        errors[module] = str(exc)
print(json.dumps({"installed_extras": present, "final_step": result.final_step,
                  "checkpoint": str(result.checkpoint), "errors": errors}))
"""


@pytest.mark.slow  # a fresh venv with torch, gymnasium and MuJoCo: about a minute of installs here
def test_the_wheel_without_extras_trains_the_core_and_names_the_missing_extras(tmp_path):
    wheel = build_wheel(tmp_path / "wheel")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py, a2pr = venv / "bin" / "python", venv / "bin" / "a2pr"
    # Nothing of the checkout on the path: with PYTHONPATH at the repository, pip would take the
    # a2pr.egg-info that building the wheel left there for an installed a2pr and skip the wheel.
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env |= {"A2PR_DATA_DIR": str(tmp_path / "data"), "OMP_NUM_THREADS": "1"}
    # Dependencies from this machine's registries (pip's configured index and --find-links).
    r = subprocess.run(
        [str(py), "-m", "pip", "install", "-q", str(wheel)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    script = tmp_path / "core_only.py"
    script.write_text(CORE_ONLY)
    r = subprocess.run(
        [str(py), str(script), str(tmp_path / "run")],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["installed_extras"] == []  # none of the extras came with the core
    assert out["final_step"] == 20 and out["checkpoint"].endswith("step_00000020.a2pr")
    assert set(out["errors"]) == {"services.learner", "services.evaluator", "services.telemetry", "a2pr.v1"}
    assert all(e.endswith("pip install 'a2pr[service]'") for e in out["errors"].values())
    # The console script: the core's commands work, the service's say what to install.
    r = subprocess.run([str(a2pr), "--help"], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "up                  (not installed: pip install 'a2pr[service]')" in r.stdout
    r = subprocess.run([str(a2pr), "up", "--steps", "5"], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip().endswith("pip install 'a2pr[service]'"), r.stderr
    r = subprocess.run(
        [str(a2pr), "data", "plot", "maze", "--size", "2000", "--out", str(tmp_path / "m.png")],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 2 and r.stderr.strip().endswith("pip install 'a2pr[report]'"), r.stderr
    r = subprocess.run(
        [str(a2pr), "eval", out["checkpoint"], "--episodes", "1", "--mc-states", "0", "--json"],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0 and json.loads(r.stdout)["step"] == 20, r.stderr[-2000:]


# ------------------------------------------------------------------ ranges, constraints, license

RUNTIME_EXTRAS = ("service", "zoo", "report", "minari", "tensorboard")


def _constraints() -> dict[str, str]:
    """constraints.txt as {canonical name: exact version}."""
    from packaging.utils import canonicalize_name

    out = {}
    for line in (REPO / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, sep, version = line.partition("==")
            assert sep and version, f"constraints.txt: expected NAME==VERSION, got {line!r}"
            out[canonicalize_name(name)] = version
    return out


def _requirements(groups: tuple[str, ...]):
    from packaging.requirements import Requirement

    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(d) for d in project["dependencies"]]
    for group in groups:
        reqs += [Requirement(d) for d in project["optional-dependencies"][group]]
    return reqs


def test_runtime_dependencies_are_ranges_that_admit_the_constraints_versions():
    """A library's dependencies are compatible ranges (a lower and an upper bound, no exact pin),
    and each range admits the exact version constraints.txt (what CI installs) holds."""
    from packaging.utils import canonicalize_name

    pinned = _constraints()
    for req in _requirements(RUNTIME_EXTRAS):
        ops = {s.operator for s in req.specifier}
        assert "==" not in ops and ">=" in ops and "<" in ops, f"{req}: expected a range like >=A,<B"
        version = pinned.get(canonicalize_name(req.name))
        assert version is not None, f"{req.name} is not in constraints.txt"
        assert req.specifier.contains(version, prereleases=True), f"{req} does not admit constraints.txt's {version}"
    for req in _requirements(("dev",)):  # the dev tools may be exact (formatter, type checker)
        version = pinned.get(canonicalize_name(req.name))
        assert version is not None and req.specifier.contains(version, prereleases=True), (str(req), version)


def test_constraints_keep_the_cpu_torch_line_and_one_grpcio_version():
    pinned = _constraints()
    assert pinned["torch"] == "2.13.0"  # no +cpu label: matches the CPU and CUDA wheels alike
    grpc = {name: v for name, v in pinned.items() if name == "grpcio" or name.startswith("grpcio-")}
    assert {"grpcio", "grpcio-health-checking", "grpcio-reflection", "grpcio-tools"} <= set(grpc)
    assert len(set(grpc.values())) == 1, grpc


def test_make_setup_and_the_image_install_the_constraints():
    makefile = (REPO / "Makefile").read_text()
    assert re.search(r"^\t\$\(BIN\)/pip install .*-c constraints\.txt -e \"\.\[all,dev\]\"$", makefile, re.M)
    assert re.search(r"^\$\(STAMP\): pyproject\.toml constraints\.txt$", makefile, re.M)
    assert "-c constraints.txt -r /tmp/requirements.txt" in (REPO / "deploy" / "Dockerfile").read_text()


def test_license_file_is_the_mit_license_pyproject_declares():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert project["license"] == "MIT" and project["license-files"] == ["LICENSE"]
    text = (REPO / "LICENSE").read_text()
    assert text.startswith("MIT License") and "Permission is hereby granted, free of charge" in text


def test_the_minari_extra_can_reach_minaris_default_remote():
    """``a2pr[minari]`` brings huggingface_hub, which Minari's default remote (hf://farama-minari)
    needs for ``minari download``; nothing here touches the network."""
    (req,) = _requirements(("minari",))[-1:]
    assert req.name == "minari" and "hf" in req.extras
    from minari.storage.remotes import DEFAULT_REMOTE
    from minari.storage.remotes.huggingface import HuggingFaceStorage

    assert DEFAULT_REMOTE.startswith("hf://") and HuggingFaceStorage.__name__
