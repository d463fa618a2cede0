"""The API reference of a2pr_core builds (``make docs``: pdoc over the docstrings): every module
imports and gets a page, and a docstring's reference to something that does not exist fails."""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def api_docs():
    spec = importlib.util.spec_from_file_location("build_api_docs", REPO / "scripts" / "build_api_docs.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_reference_builds_with_a_page_per_module_and_no_problem(api_docs, tmp_path: Path) -> None:
    assert api_docs.build(tmp_path) == []
    training = (tmp_path / "a2pr_core" / "training.html").read_text()
    assert "Trainer" in training and "TrainingCallbacksBase" in training
    assert "load_checkpoint" in (tmp_path / "a2pr_core" / "checkpoint.html").read_text()
    assert (tmp_path / "a2pr_core" / "config.html").is_file() and (tmp_path / "index.html").is_file()


def test_a_reference_to_nothing_is_reported(api_docs, monkeypatch: pytest.MonkeyPatch) -> None:
    fake = types.ModuleType("a2pr_core._fake_for_docs")
    fake.__doc__ = "Uses :func:`load_nothing` and ``a2pr_core.config.NoSuchConfig``; :class:`Path` is fine."

    def helper() -> None:
        """See :func:`helper` (itself) and :func:`missing_helper`."""

    helper.__module__ = fake.__name__
    fake.helper = helper  # type: ignore[attr-defined]
    fake.Path = Path  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, fake.__name__, fake)
    problems = api_docs.broken_references([fake.__name__])
    assert problems == [
        "a2pr_core._fake_for_docs: 'load_nothing' does not resolve",
        "a2pr_core._fake_for_docs: 'a2pr_core.config.NoSuchConfig' does not resolve",
        "a2pr_core._fake_for_docs.helper: 'missing_helper' does not resolve",
    ]
