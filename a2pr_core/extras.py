"""The optional parts of a2pr and the ``pip install`` line that brings each one.

``pip install a2pr`` gives the core (training, evaluation, datasets, checkpoints). The rest comes
with extras declared in ``pyproject.toml``: ``service`` (gRPC learner, Ray evaluators, MCAP,
Prometheus), ``zoo`` (training the behavior policies), ``report`` (plots and suite reports),
``minari`` (Minari datasets), ``tensorboard`` (TensorBoard event files); ``all`` is every one
of them. Code that needs an extra calls :func:`require` first, so a missing one fails with the
line to run instead of a bare ``ModuleNotFoundError`` deep inside a library.
"""

from __future__ import annotations

import importlib.util

# extra -> the top-level modules it provides (tests/test_packaging.py checks these against
# the extras of pyproject.toml).
EXTRAS: dict[str, tuple[str, ...]] = {
    "service": (
        "grpc",
        "grpc_health",
        "grpc_reflection",
        "google.protobuf",
        "ray",
        "mcap",
        "mcap_protobuf",
        "prometheus_client",
        "yaml",
    ),
    "zoo": ("stable_baselines3",),
    "report": ("matplotlib", "rliable", "arch", "pandas"),
    "minari": ("minari",),
    "tensorboard": ("tensorboard",),
}


class MissingExtraError(ModuleNotFoundError):
    """An optional dependency is not installed; the message names the ``pip install`` line."""


def install_line(extra: str) -> str:
    return f"pip install 'a2pr[{extra}]'"


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:  # a dotted name whose parent package is missing
        return False


def missing(extra: str) -> list[str]:
    """The modules of ``extra`` that cannot be imported (empty when it is installed)."""
    if extra not in EXTRAS:
        raise ValueError(f"extra: expected one of {sorted(EXTRAS)}, got {extra!r}")
    return [m for m in EXTRAS[extra] if not _installed(m)]


def require(extra: str, what: str | None = None) -> None:
    """Raise :class:`MissingExtraError` unless every module of ``extra`` is importable.

    ``what`` names the feature in the message (default: "this").
    """
    absent = missing(extra)
    if absent:
        raise MissingExtraError(
            f"{what or 'this'} needs a2pr's optional '{extra}' dependencies "
            f"({', '.join(absent)} not installed): {install_line(extra)}",
            name=absent[0],
        )
