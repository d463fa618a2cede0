"""The installable package holds every module, the generated API and the zoo weights."""

from __future__ import annotations

import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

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


def test_wheel_contains_api_and_zoo(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path), str(REPO)],
                   check=True, capture_output=True, timeout=300)
    (wheel,) = tmp_path.glob("a2pr-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"a2pr/v1/learner_pb2.py", "a2pr/v1/learner_pb2_grpc.py", "a2pr/v1/learner.proto"} <= names
    assert not any(n.startswith("proto/") for n in names)  # never shadow proto-plus's package
    zoo = [n for n in names if n.startswith("a2pr_core/data/factory/zoo/")]
    assert any(n.endswith("manifest.json") for n in zoo) and any(n.endswith(".safetensors") for n in zoo)
    assert "services/cli/main.py" in names
