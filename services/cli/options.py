"""Option parsers shared by the sub-commands that take hyperparameters (train, submit, up)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import typing
from collections.abc import Collection, Mapping, Sequence
from typing import Any


def parse_override(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` for ``--set``; VALUE is JSON where it parses (numbers, true/false), else a string."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"--set expects KEY=VALUE, got {text!r}")
    try:
        value: Any = json.loads(raw)
    except ValueError:
        value = raw
    return key.strip(), value


def parse_sigmas(text: str) -> list[float]:
    """``0.1,1.0`` for ``--noise-sigmas``."""
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--noise-sigmas expects numbers separated by commas, got {text!r}") from None


# ------------------------------------------------------------------------------------------
# Flags generated from a config dataclass (a2pr_core.config.TrainConfig): one source for
# every run setting's name, type, choices, bounds, default and help.
# ------------------------------------------------------------------------------------------


def flag_name(field_name: str) -> str:
    """The option of a config field: ``--eval-every``; ``overrides`` is ``--set KEY=VALUE``."""
    return "--set" if field_name == "overrides" else "--" + field_name.replace("_", "-")


def _bounds(meta: Mapping[str, Any]) -> str:
    parts = []
    if meta.get("positive"):
        parts.append("> 0")
    if "min" in meta:
        parts.append(f">= {meta['min']:g}" if isinstance(meta["min"], float) else f">= {meta['min']}")
    if "max" in meta:
        parts.append(f"<= {meta['max']}")
    if "max_items" in meta:
        parts.append(f"at most {meta['max_items']}")
    return ", ".join(parts)


def _shown(value: Any) -> str:
    if isinstance(value, (tuple, list)):
        return ",".join(map(str, value)) or "none"
    if isinstance(value, dict):
        return "none"
    return repr(value) if value == "" else str(value)


def add_config_arguments(
    p: argparse.ArgumentParser,
    fields: Sequence[dataclasses.Field[Any]],
    defaults: Mapping[str, Any] | None = None,
    server_defaults: Collection[str] = (),
    config_cls: type | None = None,
    api: bool = False,
) -> None:
    """One option per field of ``config_cls`` in ``fields``, typed, bounded and documented by
    the field's metadata (doc, choices, min/max). Its default is ``defaults[name]``, else the
    field's own; a name in ``server_defaults`` defaults to None (the server applies the
    field's default), and its help still says which. ``api``: the options of a request to a
    learner, whose help is a field's ``api_doc`` where it has one (what the learner accepts)."""
    hints = typing.get_type_hints(config_cls) if config_cls is not None else {}
    for f in fields:
        meta = f.metadata
        if f.default is not dataclasses.MISSING:
            own = f.default
        elif f.default_factory is not dataclasses.MISSING:
            own = f.default_factory()
        else:
            raise TypeError(f"config field {f.name!r} has no default")
        shown = (defaults or {}).get(f.name, own)
        default = (defaults or {}).get(f.name, None if f.name in server_defaults else own)
        bounds = _bounds(meta)
        text = meta.get("api_doc" if api and "api_doc" in meta else "doc", "").replace("%", "%%")
        help_text = f"{text} ({bounds + '; ' if bounds else ''}default: {_shown(shown)})"
        kind = hints.get(f.name, type(own))
        if f.name == "overrides":
            p.add_argument(
                "--set",
                dest="overrides",
                action="append",
                type=parse_override,
                default=[],
                metavar="KEY=VALUE",
                help=f"{text} Repeatable, e.g. --set w2=0.4 --set variant=paper.",
            )
            continue
        kwargs: dict[str, Any] = {"dest": f.name, "default": default, "help": help_text}
        if "choices" in meta:
            kwargs["choices"] = list(meta["choices"])
        if typing.get_origin(kind) is tuple:
            kwargs.update(type=parse_sigmas, metavar="X,Y", default=list(default) if default is not None else None)
        elif kind is bool:
            kwargs["action"] = argparse.BooleanOptionalAction  # --flush-denormal / --no-flush-denormal
        elif kind in (int, float):
            kwargs["type"] = kind
        p.add_argument(flag_name(f.name), **kwargs)


def config_values(
    args: argparse.Namespace,
    fields: Sequence[dataclasses.Field[Any]],
) -> dict[str, Any]:
    """The parsed values of ``add_config_arguments``' options, by field name (None: not given)."""
    out: dict[str, Any] = {}
    for f in fields:
        value = getattr(args, f.name)
        if f.name == "overrides":
            value = dict(value)
        elif isinstance(value, list):
            value = tuple(value)
        out[f.name] = value
    return out
