"""Build the API reference of ``a2pr_core`` from its docstrings with pdoc, and check it.

Usage (from anywhere; ``make docs`` runs the first)::

    python scripts/build_api_docs.py --out docs/api     # HTML, one page per module
    python scripts/build_api_docs.py --check            # build into a temporary directory

Exit 1, naming each problem, when a module fails to import (pdoc warns and leaves it out) or
when a docstring refers to something that does not exist: a Sphinx role (``:func:`require```,
``:class:`Trainer```) or a dotted ``a2pr_core.…`` name in backticks that does not resolve from
the module where it is written. ``tests/test_api_docs.py`` runs ``--check``.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import os
import re
import sys
import tempfile
import warnings
from pathlib import Path
from types import ModuleType
from typing import Any

REPO_ROOT = Path(__file__).resolve().parent.parent
PACKAGE = "a2pr_core"
ROLE = re.compile(r":(?:func|class|meth|mod|attr|data|exc|obj):`~?([\w.]+)`")
DOTTED = re.compile(rf"``?({PACKAGE}(?:\.\w+)+)(?:\(\))?``?")


def _resolve(name: str, namespaces: list[dict[str, Any]]) -> bool:
    """Whether ``name`` (dotted or bare) names something, looked up first in ``namespaces``."""
    head, *rest = name.split(".")
    for ns in namespaces:
        if head in ns:
            obj = ns[head]
            try:
                for part in rest:
                    obj = getattr(obj, part)
            except AttributeError:
                continue
            return True
    parts = name.split(".")
    for i in range(len(parts), 0, -1):  # the longest importable module prefix, then attributes
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        try:
            for part in parts[i:]:
                obj = getattr(obj, part)
        except AttributeError:
            return False
        return True
    return False


def _own_doc(obj: Any) -> str:
    """The docstring written on ``obj`` itself (not one inherited from a base class, as torch's)."""
    if isinstance(obj, (classmethod, staticmethod)):
        obj = obj.__func__
    doc = vars(obj).get("__doc__") if inspect.isclass(obj) else getattr(obj, "__doc__", None)
    return inspect.cleandoc(doc) if isinstance(doc, str) else ""


def _docstrings(module: ModuleType) -> list[tuple[str, str, list[dict[str, Any]]]]:
    """(qualified name, docstring, lookup namespaces) of the module and what it defines."""
    out = [(module.__name__, _own_doc(module), [vars(module)])]
    for name, obj in vars(module).items():
        if getattr(obj, "__module__", None) != module.__name__:
            continue
        if inspect.isclass(obj):
            out.append((f"{module.__name__}.{name}", _own_doc(obj), [vars(obj), vars(module)]))
            for attr, member in vars(obj).items():
                if inspect.isfunction(member) or isinstance(member, (property, classmethod, staticmethod)):
                    doc = _own_doc(member)
                    out.append((f"{module.__name__}.{name}.{attr}", doc, [vars(obj), vars(module)]))
        elif inspect.isfunction(obj):
            out.append((f"{module.__name__}.{name}", _own_doc(obj), [vars(module)]))
    return out


def broken_references(modules: list[str]) -> list[str]:
    problems = []
    for module_name in modules:
        module = importlib.import_module(module_name)
        for where, doc, namespaces in _docstrings(module):
            for name in ROLE.findall(doc) + DOTTED.findall(doc):
                if not _resolve(name, namespaces):
                    problems.append(f"{where}: {name!r} does not resolve")
    return problems


def build(out_dir: Path) -> list[str]:
    """Render the reference into ``out_dir``; returns the problems found (empty: all good)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    sys.path.insert(0, str(REPO_ROOT))
    import pdoc
    import pdoc.extract
    import pdoc.render

    pdoc.render.configure(docformat="restructuredtext", show_source=False, search=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        modules = list(pdoc.extract.walk_specs([PACKAGE]))
        pdoc.pdoc(PACKAGE, output_directory=out_dir)
    problems = [f"pdoc: {w.message}" for w in caught if "pdoc" in (w.filename or "") or "Error" in str(w.message)]
    problems += broken_references(modules)
    pages = sorted(p.relative_to(out_dir).as_posix() for p in out_dir.rglob("*.html"))
    missing = [m for m in modules if f"{m.replace('.', '/')}.html" not in pages]
    problems += [f"{m}: no page was written" for m in missing]
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--out", type=Path, help="write the HTML reference here")
    group.add_argument("--check", action="store_true", help="build into a temporary directory and only check")
    args = parser.parse_args(argv)
    if args.check:
        with tempfile.TemporaryDirectory() as tmp:
            problems = build(Path(tmp))
    else:
        problems = build(args.out)
    for problem in problems:
        print(problem, file=sys.stderr)
    if problems:
        return 1
    print(f"API reference of {PACKAGE}: {'checked' if args.check else args.out / 'index.html'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
