"""``a2pr data`` and ``a2pr zoo`` as a user types them (the real parsers, in-process)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from services.cli import data, zoo


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="a2pr")
    sub = parser.add_subparsers()
    data.register(sub)
    zoo.register(sub)
    args = parser.parse_args(argv)
    return int(args.func(args))


def test_make_info_and_plot_maze(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = str(tmp_path)
    assert run(["data", "make", "maze", "--size", "400", "--data-dir", d, "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "maze-n400-s0.hdf5" in out and "by transitions" in out
    assert run(["data", "make", "maze", "--size", "400", "--data-dir", d]) == 0
    assert "cached" in capsys.readouterr().out
    assert run(["data", "info", "maze", "--size", "400", "--data-dir", d]) == 0
    assert "infos/qpos" in capsys.readouterr().out
    assert run(["data", "info", str(tmp_path / "maze-n400-s0.hdf5"), "--json"]) == 0
    assert '"format_version": 1' in capsys.readouterr().out
    png = tmp_path / "maze.png"
    assert run(["data", "plot", "maze", "--size", "400", "--data-dir", d, "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_input_exits_2_with_a_message(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["data", "make", "hoper-medium", "--data-dir", str(tmp_path)]) == 2
    assert "hopper-medium" in capsys.readouterr().err
    assert run(["data", "make", "maze", "--size", "0", "--data-dir", str(tmp_path)]) == 2
    assert "size" in capsys.readouterr().err
    assert run(["data", "info", "maze", "--data-dir", str(tmp_path)]) == 1
    assert "a2pr data make maze" in capsys.readouterr().out


def test_lists(capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["data", "list"]) == 0
    out = capsys.readouterr().out
    assert "hopper-medium-replay" in out and "maze" in out
    assert run(["zoo", "list"]) == 0
    assert "ant" in capsys.readouterr().out
