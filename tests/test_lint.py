"""The lint and type-check configuration catches what it is meant to, and `make test` runs it
before pytest (the tree's own cleanliness is `make lint`'s job)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _tool(name: str) -> str:
    path = BIN / name
    if not path.exists():
        found = shutil.which(name)
        if found is None:
            pytest.fail(f"{name} is not installed: pip install -e '.[dev]'")
        return found
    return str(path)


def test_make_test_runs_ruff_and_mypy_before_pytest():
    r = subprocess.run(
        ["make", "-n", "test", "VENV=/nonexistent-venv"], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()

    def first(word: str) -> int:
        return next(i for i, line in enumerate(lines) if word in line)

    assert first("ruff check .") < first("ruff format --check .") < first("mypy") < first("pytest -q")


def test_ruff_refuses_unused_imports_blanket_ignores_and_long_lines(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("import os\n\n\nx: int = 1  # type: ignore\n" + f"y = '{'a' * 130}'\n")
    r = subprocess.run(
        [_tool("ruff"), "check", "--config", str(REPO / "pyproject.toml"), "--output-format", "concise", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 1
    assert {"F401", "PGH003", "E501"} <= {tok for line in r.stdout.splitlines() for tok in line.split()}


def test_ruff_format_check_fails_on_unformatted_code(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("x = {  'a':1 }\n")
    r = subprocess.run(
        [_tool("ruff"), "format", "--check", "--config", str(REPO / "pyproject.toml"), str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 1 and "1 file would be reformatted" in r.stdout


def test_mypy_refuses_type_errors_and_unexplained_or_unused_ignores(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text('x: int = "a"\ny: int = 1  # type: ignore[assignment]\nz: int = "b"  # type: ignore\n')
    r = subprocess.run(
        [_tool("mypy"), "--config-file", str(REPO / "pyproject.toml"), "--no-incremental", str(bad)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert r.returncode == 1, r.stdout
    assert "bad.py:1: error: Incompatible types in assignment" in r.stdout
    assert 'bad.py:2: error: Unused "type: ignore" comment' in r.stdout
    assert 'bad.py:3: error: "type: ignore" comment without error code' in r.stdout


@pytest.mark.parametrize("script", sorted((REPO / "scripts").glob("*.sh")), ids=lambda p: p.name)
def test_shell_scripts_parse(script):
    subprocess.run(["bash", "-n", str(script)], check=True)


def test_budget_background_refuses_an_unknown_chain_or_verb_before_starting_anything():
    script = REPO / "scripts" / "budget_background.sh"
    bad_chain = subprocess.run([str(script), "stop", "locomotion"], capture_output=True, text=True)
    assert bad_chain.returncode == 2 and "no chain named 'locomotion' (a2pr, baselines, short)" in bad_chain.stderr
    bad_verb = subprocess.run([str(script), "restart"], capture_output=True, text=True)
    assert bad_verb.returncode == 2 and "usage:" in bad_verb.stderr
