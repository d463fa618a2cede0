"""docs/deploy.md's commands are real (each parses with the a2pr or ray parser) and are the
containers' commands: the ports and switches docker-compose.yml gives each one are the ones the
guide gives it on separate machines, and the ports table lists every port the stack listens on."""

from __future__ import annotations

import re
import shlex
from typing import Any

import pytest

from tests.deploy.stack import REPO, command_of, container_ports, load_compose

DOC = REPO / "docs" / "deploy.md"


def doc_commands() -> list[list[str]]:
    """Every ``a2pr ...`` and ``ray start ...`` command in the doc's bash blocks."""
    out = []
    for block in re.findall(r"```bash\n(.*?)```", DOC.read_text(), re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("  #", 1)[0].strip()
            line = re.sub(r"^docker compose run --rm \S+ ", "", line)
            if line.startswith(("a2pr ", "ray start ")):
                out.append(shlex.split(line.replace("HOST_", "host-")))
    return out


def parse(argv: list[str]) -> tuple[str, dict[str, Any]]:
    """(kind, options) of a command: learner, evaluator, submit, ray-head or ray-worker."""
    if argv[0] == "a2pr":
        from services.cli.main import build_parser

        ns = build_parser().parse_args(argv[1:])
        return ns.command, vars(ns)
    from ray.scripts.scripts import start

    params = start.make_context("start", argv[2:]).params
    return ("ray-head" if params["head"] else "ray-worker"), params


def compose_commands() -> dict[str, dict[str, Any]]:
    services = load_compose()["services"]
    head = command_of(services["ray-head"])
    i = head.index("--")
    return {
        "learner": parse(command_of(services["learner"]))[1],
        "ray-head": parse(["ray", "start", "--head", *head[1:i]])[1],
        "evaluator": parse(head[i + 1 :])[1],
        "ray-worker": parse(command_of(services["ray-worker"]))[1],
    }


# Options the guide must give each process as compose does (hosts, paths and sizes may differ).
SAME = {
    "learner": ("port", "metrics_port", "web_port", "host", "insecure"),
    "ray-head": (
        "port",
        "ray_client_server_port",
        "num_cpus",
        "dashboard_host",
        "dashboard_port",
        "dashboard_agent_listen_port",
        "metrics_export_port",
        "disable_usage_stats",
    ),
    "evaluator": ("metrics_port", "metrics_host"),
    "ray-worker": ("dashboard_agent_listen_port", "metrics_export_port", "disable_usage_stats", "block"),
}


def test_every_command_in_the_guide_parses() -> None:
    commands = doc_commands()
    kinds = [parse(argv)[0] for argv in commands]
    assert {"learner", "evaluator", "submit", "ray-head", "ray-worker"} <= set(kinds), kinds


@pytest.mark.parametrize("kind", sorted(SAME))
def test_the_guide_runs_what_the_containers_run(kind: str) -> None:
    compose = compose_commands()[kind]
    guide = [opts for k, opts in map(parse, doc_commands()) if k == kind]
    assert guide, f"docs/deploy.md has no {kind} command"
    for opts in guide:
        for name in SAME[kind]:
            assert opts[name] == compose[name], (
                f"{kind} --{name.replace('_', '-')}: guide {opts[name]!r}, compose {compose[name]!r}"
            )


def test_the_ports_table_lists_every_port_the_stack_listens_on() -> None:
    table = DOC.read_text().split("### Ports to open", 1)[1].split("\n## ", 1)[0]
    services = load_compose()["services"]
    for name, svc in services.items():
        for port in container_ports(svc):
            assert re.search(rf"\b{port}(/tcp|\b)", table), f"{name}'s port {port} is not in the ports table"
