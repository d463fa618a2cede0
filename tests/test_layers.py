"""The layering docs/architecture.md draws, held against every import in the tree (module level
and inside functions alike): each import points down the list of layers, and no two files
import each other, directly or around a loop."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# Highest first. A module belongs to the first layer whose prefix it starts with.
LAYERS = (
    "services.cli",
    "services.evaluator",
    "services.learner",
    "services.telemetry",
    "services.serde",
    "services.records",
    "services.security",
    "a2pr",  # proto/a2pr: the API and its generated code
    "a2pr_core.experiments",
    "a2pr_core",
)
OUTSIDE_WORLD = ("grpc", "ray", "mcap", "prometheus_client", "connectrpc", "cheroot")


def module_files() -> dict[str, Path]:
    files = {}
    for root, package in ((REPO / "a2pr_core", "a2pr_core"), (REPO / "services", "services")):
        for path in root.rglob("*.py"):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            files[".".join([package, *parts])] = path
    return files


def imports_of(name: str, path: Path) -> set[str]:
    """Every module ``name`` imports (absolute, or relative resolved), anywhere in the file."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join([*package.split(".")[: len(package.split(".")) - node.level + 1], base]).strip(".")
            found.add(base)
            found.update(f"{base}.{a.name}" for a in node.names)
    return found


def layer(module: str) -> int | None:
    for rank, prefix in enumerate(LAYERS):
        if module == prefix or module.startswith(prefix + "."):
            return rank
    return None


def graph() -> dict[str, set[str]]:
    files = module_files()
    return {name: {m for m in imports_of(name, path) if m in files and m != name} for name, path in files.items()}


def test_imports_point_down_the_layers_only() -> None:
    files = module_files()
    upward = []
    for name, path in files.items():
        here = layer(name)
        for target in imports_of(name, path):
            there = layer(target)
            if there is not None and here is not None and there < here:
                upward.append(f"{name} -> {target}")
    assert not upward, "imports from a lower layer to a higher one: " + ", ".join(sorted(upward))


def test_the_core_never_imports_the_outside_world() -> None:
    files = module_files()
    bad = [
        f"{name} -> {m}"
        for name, path in files.items()
        if name.startswith("a2pr_core")
        for m in imports_of(name, path)
        if m.split(".")[0] in OUTSIDE_WORLD or m.split(".")[0] == "a2pr"
    ]
    assert not bad, bad


def test_the_dataset_factory_does_not_import_the_algorithms() -> None:
    edges = graph()
    bad = [f"{a} -> {b}" for a in edges if a.startswith("a2pr_core.data.factory") for b in edges[a] if ".algos" in b]
    assert not bad, bad


def test_no_import_loop_between_files() -> None:
    edges = graph()
    # Packages' __init__ files only hand names on; a loop through one is not a loop of code.
    inits = {n for n, p in module_files().items() if p.name == "__init__.py"}
    edges = {a: {b for b in bs if b not in inits} for a, bs in edges.items() if a not in inits}
    state: dict[str, int] = {}
    loops: list[list[str]] = []

    def visit(node: str, trail: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                loops.append(trail[trail.index(nxt) :] + [nxt])
            elif nxt not in state:
                visit(nxt, [*trail, nxt])
        state[node] = 2

    for start in sorted(edges):
        if start not in state:
            visit(start, [start])
    assert not loops, "import loops: " + "; ".join(" -> ".join(loop) for loop in loops)


def test_the_checks_see_the_imports_they_judge() -> None:
    """A check that read no import would pass on anything."""
    edges = graph()
    assert "a2pr_core.torchutil" in edges["a2pr_core.algos.a2pr"]
    assert "services.learner.connect" in edges["services.learner.console.app"]
    assert layer("services.learner.console.app") < layer("services.serde") < layer("a2pr_core.training")


def test_every_module_has_a_layer() -> None:
    """A new package outside the list would escape the checks above: it must be placed first."""
    unplaced = sorted(n for n in module_files() if n != "services" and layer(n) is None)
    assert not unplaced, f"modules in no layer of LAYERS (add them where docs/architecture.md puts them): {unplaced}"
