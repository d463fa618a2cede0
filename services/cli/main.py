"""Entry point of the ``a2pr`` console script.

Each sub-command lives in its own module exposing ``register(subparsers)``; the module adds
its parser and sets ``func`` (a callable taking the parsed namespace and returning an exit
code). Modules are imported lazily by name so that ``a2pr --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

# Sub-command modules, in the order ``--help`` lists them.
COMMAND_MODULES: tuple[str, ...] = (
    "services.cli.train",
    "services.cli.data",
    "services.cli.zoo",
    "services.cli.learner",
    "services.cli.runs",
    "services.cli.up",
    "services.cli.bench",
    "services.cli.evaluator",
    "services.cli.suite",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="a2pr",
        description="a2pr: offline RL with A2PR (ICML 2024), TD3+BC and IQL; "
        "a gRPC learner, Ray evaluators, MCAP and Prometheus telemetry.",
    )
    parser.add_argument("--log-level", default="INFO", help="logging level (default: INFO)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
