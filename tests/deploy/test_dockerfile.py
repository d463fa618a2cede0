"""deploy/Dockerfile without a Docker engine: its dependency step, run here with pip stubbed
out, installs constraints.txt's torch from the right index for each TORCH_VARIANT and then
exactly pyproject.toml's core dependencies and its service and report extras, constrained to
constraints.txt's versions; a wrong variant
stops the build; the runtime stage runs the entrypoint as a non-root user."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from tests.deploy.stack import DOCKERFILE, REPO

PROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
PINS = PROJECT["dependencies"]
# The image holds the core and the extras its roles need (learner, evaluators, suites).
IMAGE_PINS = PINS + PROJECT["optional-dependencies"]["service"] + PROJECT["optional-dependencies"]["report"]


def dependency_step() -> str:
    """The shell of the RUN that installs the dependencies (the one that reads pyproject.toml)."""
    text = DOCKERFILE.read_text().replace("\\\n", "\n")
    runs = re.findall(r"^RUN (.*?)(?=^\S)", text + "\nEND", re.M | re.S)
    (step,) = [r for r in runs if "pyproject.toml" in r and "TORCH_VARIANT" in r]
    return step


def run_step(tmp_path: Path, variant: str, **args: str) -> tuple[subprocess.CompletedProcess[str], list[str]]:
    """The step with pip stubbed (it logs its arguments, and the find-links and cert it was given
    through the environment to ``pip-env.log``); ``args``: build args other than the variant."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    log = tmp_path / "pip.log"
    pip = bin_dir / "pip"
    pip.write_text(
        f'#!/bin/sh\necho "$@" >> {log}\n'
        f'echo "find-links=${{PIP_FIND_LINKS-}} cert=${{PIP_CERT-}}" >> {tmp_path / "pip-env.log"}\n'
    )
    pip.chmod(0o755)
    (bin_dir / "python").symlink_to(sys.executable)
    (bin_dir / "python3").symlink_to(sys.executable)
    work = tmp_path / "src"
    work.mkdir()
    shutil.copy(REPO / "pyproject.toml", work)
    shutil.copy(REPO / "constraints.txt", work)
    script = dependency_step().replace("/opt/a2pr/bin/pip", str(pip))
    script = script.replace("/tmp/requirements.txt", str(tmp_path / "requirements.txt"))
    env = {
        **os.environ,
        "PATH": f"{bin_dir}:{os.environ['PATH']}",
        "TORCH_VARIANT": variant,
        "TORCH_CPU_INDEX": "https://example.invalid/whl/cpu",
        "WHEELS": "",
        "CA_BUNDLE": "",
        **args,
    }
    env.pop("PIP_FIND_LINKS", None)
    env.pop("PIP_CERT", None)
    r = subprocess.run(["bash", "-c", script], cwd=work, env=env, capture_output=True, text=True, timeout=60)
    calls = log.read_text().splitlines() if log.exists() else []
    return r, calls


def torch_pin() -> str:
    (pin,) = [d for d in (REPO / "constraints.txt").read_text().splitlines() if re.match(r"torch==", d)]
    return pin


def test_cpu_variant_installs_the_pinned_torch_from_the_cpu_index_then_the_pins(tmp_path: Path) -> None:
    r, calls = run_step(tmp_path, "cpu")
    assert r.returncode == 0, r.stderr
    assert calls[0] == f"install --index-url https://example.invalid/whl/cpu {torch_pin()}"
    assert calls[1] == f"install -c constraints.txt -r {tmp_path / 'requirements.txt'}"
    assert (tmp_path / "requirements.txt").read_text().splitlines() == IMAGE_PINS


def test_cuda_variant_installs_the_pinned_torch_from_the_default_index(tmp_path: Path) -> None:
    r, calls = run_step(tmp_path, "cuda")
    assert r.returncode == 0, r.stderr
    assert calls[0] == f"install {torch_pin()}"


def test_offline_build_args_reach_pip_and_are_unset_by_default(tmp_path: Path) -> None:
    (tmp_path / "default").mkdir()
    r, _ = run_step(tmp_path / "default", "cpu")
    assert r.returncode == 0, r.stderr
    assert set((tmp_path / "default" / "pip-env.log").read_text().splitlines()) == {"find-links= cert="}
    (tmp_path / "offline").mkdir()
    r, _ = run_step(tmp_path / "offline", "cpu", WHEELS="http://127.0.0.1:8000/", CA_BUNDLE="/etc/ssl/ca.pem")
    assert r.returncode == 0, r.stderr
    lines = set((tmp_path / "offline" / "pip-env.log").read_text().splitlines())
    assert lines == {"find-links=http://127.0.0.1:8000/ cert=/etc/ssl/ca.pem"}


def test_an_unknown_variant_stops_the_build(tmp_path: Path) -> None:
    r, calls = run_step(tmp_path, "rocm")
    assert r.returncode == 2 and "TORCH_VARIANT: expected cpu or cuda, got 'rocm'" in r.stderr
    assert calls == []


def test_runtime_stage_is_non_root_with_the_entrypoint() -> None:
    runtime = DOCKERFILE.read_text().split("AS runtime", 1)[1]
    assert re.search(r"^USER a2pr$", runtime, re.M)
    assert re.search(r'^ENTRYPOINT \["/opt/a2pr/deploy/entrypoint.sh"\]$', runtime, re.M)
    # The build context carries what the COPY lines need and nothing the image must not hold.
    ignored = (REPO / ".dockerignore").read_text()
    for must_skip in (".git", ".venv", "runs/", "*.hdf5", "*.mcap"):
        assert must_skip in ignored


@pytest.mark.parametrize("arg", ["TORCH_VARIANT", "PYTHON_VERSION", "BASE_IMAGE", "TORCH_CPU_INDEX"])
def test_build_args_have_defaults(arg: str) -> None:
    assert re.search(rf"^ARG {arg}=\S+", DOCKERFILE.read_text(), re.M), f"ARG {arg} needs a default"
