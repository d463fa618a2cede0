"""Entry point of the ``a2pr`` console script.

Each sub-command lives in its own module exposing ``register(subparsers)``; the module adds
its parser and sets ``func`` (a callable taking the parsed namespace and returning an exit
code). Modules are imported lazily by name so that ``a2pr --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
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
# The commands of the modules that need the `service` extra (gRPC, Ray, ...): without it they
# are still listed, and fail with the `pip install` line (tests/test_packaging.py keeps this in
# step with what the modules register).
SERVICE_COMMANDS: dict[str, tuple[str, ...]] = {
    "services.cli.learner": ("learner",),
    "services.cli.runs": ("submit", "watch", "runs"),
    "services.cli.up": ("up",),
    "services.cli.evaluator": ("evaluator",),
}


def build_parser() -> argparse.ArgumentParser:
    # Imported here, not at the top: importing a2pr_core sets its OpenMP default, which must
    # come after preset_omp_wait_policy (main).
    from a2pr_core.extras import missing

    parser = argparse.ArgumentParser(
        prog="a2pr",
        description="a2pr: offline RL with A2PR (ICML 2024), TD3+BC and IQL; "
        "a gRPC learner, Ray evaluators, MCAP and Prometheus telemetry.",
    )
    parser.add_argument("--log-level", default="INFO", help="logging level (default: INFO)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    service_missing = missing("service")
    for name in COMMAND_MODULES:
        if name in SERVICE_COMMANDS and service_missing:
            for command in SERVICE_COMMANDS[name]:
                _add_unavailable(sub, command)
            continue
        importlib.import_module(name).register(sub)
    return parser


def _add_unavailable(sub: argparse._SubParsersAction, command: str) -> None:
    """A command whose extra is not installed: listed by ``--help``, failing with the install line."""
    from a2pr_core.extras import install_line, require

    def fail(args: argparse.Namespace) -> int:
        require("service", "this command")  # raises MissingExtraError, which main() prints
        return 0

    # No option prefix: every argument (``--steps 5`` included) is taken, none is refused.
    p = sub.add_parser(command, help=f"(not installed: {install_line('service')})", add_help=False, prefix_chars="\0")
    p.add_argument("args", nargs="*")
    p.set_defaults(func=fail)


def preset_omp_wait_policy(argv: Sequence[str]) -> None:
    """Choose OpenMP's wait policy from ``--threads`` before torch loads its OpenMP runtime.

    One thread (the default) keeps a2pr_core's ``PASSIVE``: idle workers sleep, which is what
    survives a shared machine. Several threads get ``ACTIVE``: with sleeping workers every
    parallel op pays a wake-up, and on the 2-core development machine two PASSIVE threads were
    2x *slower* than one even when it was idle (docs/performance.md, "Threads"). A value the user set wins.
    """
    for i, tok in enumerate(argv):
        if tok == "--threads" and i + 1 < len(argv):
            value = argv[i + 1]
        elif tok.startswith("--threads="):
            value = tok.split("=", 1)[1]
        else:
            continue
        try:
            threads = int(value)
        except ValueError:
            return  # argparse reports the bad value
        if threads > 1:
            os.environ.setdefault("OMP_WAIT_POLICY", "ACTIVE")
        return


#: Read by Ray when it is imported (``ray._private.ray_constants.ENABLE_RAY_CLUSTER``): "0"
#: makes a local Ray use 127.0.0.1 as its node address and bind every port there.
RAY_LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def preset_local_ray(argv: Sequence[str]) -> None:
    """Keep a local Ray on loopback: set ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` before any
    module imports Ray, unless the command joins a cluster (``--ray-address``).

    Ray reads the variable once, at import; set later (as ``init_ray`` once did), gcs_server,
    the raylet, the dashboard agent and every worker listen on all interfaces. A multi-host
    cluster must not have it (nodes could not join), hence the exception. A value the user set
    wins.
    """
    if any(tok == "--ray-address" or tok.startswith("--ray-address=") for tok in argv):
        return
    os.environ.setdefault(RAY_LOOPBACK_ENV, "0")


def main(argv: Sequence[str] | None = None) -> int:
    preset_omp_wait_policy(sys.argv[1:] if argv is None else argv)
    preset_local_ray(sys.argv[1:] if argv is None else argv)  # before any sub-command imports ray
    parser = build_parser()
    from a2pr_core.extras import MissingExtraError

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
    except MissingExtraError as exc:  # an optional part that is not installed: say what to install
        print(f"a2pr {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
