"""README.md and docs/ stay true to the code: every ``a2pr ...`` command they quote parses with
the real CLI parser, every relative link and image resolves, and no page points at an issue
number (pages say how things work, not how they came to be)."""

from __future__ import annotations

import contextlib
import io
import re
import shlex
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# docs/bench/NOTES.md (the dated log of measurements) is held to the same links, commands and wording.
PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md")), *sorted((REPO / "docs" / "bench").glob("*.md"))]


def _name(page: Path) -> str:
    return page.relative_to(REPO).as_posix()


def quoted_commands(page: Path) -> list[str]:
    """``a2pr ...`` lines of the page's bash blocks and, in README, its inline code spans."""
    text = page.read_text()
    out = []
    for block in re.findall(r"```(?:bash|sh|console)\n(.*?)```", text, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = re.sub(r"^(\$ |docker compose run --rm \S+ )", "", line.strip())
            line = line.split("  #", 1)[0].strip()
            if line.startswith("a2pr "):
                out.append(line)
    if page.name == "README.md":
        prose = re.sub(r"```.*?```", "", text, flags=re.S)
        out += [span for span in re.findall(r"`(a2pr [^`]+)`", prose) if "..." not in span]
    return out


def parses(command: str) -> str | None:
    """None if ``command`` parses with a2pr's parser, else argparse's message."""
    from services.cli.main import build_parser

    argv = shlex.split(command)[1:]
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            build_parser().parse_args(argv)
    except SystemExit as exc:
        if exc.code not in (0, None):  # --help exits 0
            return err.getvalue().strip().splitlines()[-1]
    return None


COMMANDS = [(_name(page), command) for page in PAGES for command in quoted_commands(page)]


def test_readme_quotes_the_commands_a_newcomer_needs() -> None:
    readme = [c for page, c in COMMANDS if page == "README.md"]
    for needed in ("a2pr train ", "a2pr eval ", "a2pr submit ", "a2pr up ", "a2pr data push ", "a2pr runs export "):
        assert any(c.startswith(needed) for c in readme), needed
    text = (REPO / "README.md").read_text()
    block = re.search(r"```bash\n(.*?)```", text, re.S)
    assert block and [line.split()[:2] for line in block.group(1).splitlines()] == [["make", "run"], ["make", "test"]]
    assert len(text.splitlines()) <= 150


@pytest.mark.parametrize("page, command", COMMANDS)
def test_every_quoted_command_parses(page: str, command: str) -> None:
    error = parses(command)
    assert error is None, f"{page}: `{command}`: {error}"


def test_ci_runs_the_readme_test_command_then_the_compose_test() -> None:
    steps = [line for line in (REPO / ".ci" / "run").read_text().splitlines() if line.startswith("make ")]
    assert steps == ["make test", "make test-compose"]
    assert "make test-compose" in (REPO / "README.md").read_text()


def relative_links(page: Path) -> list[str]:
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    links = re.findall(r"!?\[[^\]]*\]\(([^)\s]+)\)", text)
    return [link for link in links if not re.match(r"[a-z]+:", link) and not link.startswith("#")]


@pytest.mark.parametrize("page", PAGES, ids=_name)
def test_every_relative_link_resolves(page: Path) -> None:
    broken = [link for link in relative_links(page) if not (page.parent / link.split("#", 1)[0]).exists()]
    assert not broken, f"{_name(page)}: {broken}"


@pytest.mark.parametrize("page", PAGES, ids=_name)
def test_no_page_refers_to_an_issue(page: Path) -> None:
    hits = re.findall(r".{0,40}\bissues?\b(?: \d+|'s)?.{0,20}", page.read_text(), re.I)
    assert not hits, f"{_name(page)}: {hits}"
