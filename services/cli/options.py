"""Every option that more than one sub-command takes, defined once: the run settings generated
from a2pr_core.config.TrainConfig (train, submit, up, and the single settings other commands
take, such as ``--device``), and one small helper per other shared flag or flag group (the
learner's address, ``--data-dir``, ``--metrics-port``, ...), each with one help text and one
default. A command that gives a shared flag another default or meaning says why where it does."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import typing
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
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
    notes: Mapping[str, str] | None = None,
) -> None:
    """One option per field of ``config_cls`` in ``fields``, typed, bounded and documented by
    the field's metadata (doc, choices, min/max). Its default is ``defaults[name]``, else the
    field's own; a name in ``server_defaults`` defaults to None (the server applies the
    field's default), and its help still says which. ``api``: the options of a request to a
    learner, whose help is a field's ``api_doc`` where it has one (what the learner accepts).
    ``notes[name]``: a sentence added to that field's help (what the setting does in this command)."""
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
        text = meta.get("api_doc" if api and "api_doc" in meta else "doc", "")
        note = (notes or {}).get(f.name) or ("" if api else CLI_NOTES.get(f.name, ""))
        text = (f"{text} {note}" if note else text).replace("%", "%%")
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


#: What a setting's flag does beyond the setting itself, in every command that has the flag.
CLI_NOTES: dict[str, str] = {
    # services.cli.main.preset_omp_wait_policy reads --threads before torch loads.
    "threads": "Above 1 also sets OMP_WAIT_POLICY=ACTIVE (unless already set).",
}


def train_setting_arguments(
    p: argparse.ArgumentParser,
    names: Sequence[str],
    defaults: Mapping[str, Any] | None = None,
    notes: Mapping[str, str] | None = None,
) -> None:
    """Options for these TrainConfig fields only, as ``a2pr train`` defines them (name, type,
    choices, bounds, default, help): for the commands that take a run setting outside a run
    (``--device`` of eval and of the learner, ``--threads`` of bench train, ...)."""
    from a2pr_core.config import TrainConfig

    by_name = {f.name: f for f in dataclasses.fields(TrainConfig)}
    add_config_arguments(p, [by_name[n] for n in names], defaults, config_cls=TrainConfig, notes=notes)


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


# ------------------------------------------------------------------------------------------
# Flags shared by several commands, one helper each: one name, help text and default.
# ------------------------------------------------------------------------------------------

DEFAULT_LEARNER_PORT = 50051
DEFAULT_LEARNER_METRICS_PORT = 9101
DEFAULT_EVALUATOR_METRICS_PORT = 9102  # another port than the learner's: both run on one machine
DEFAULT_EVALUATOR_ACTORS = 2
DATA_DIR_HELP = "dataset directory (default: $A2PR_DATA_DIR or ~/.cache/a2pr/datasets)"


def default_learner_address() -> str:
    """``$A2PR_LEARNER`` if set, else ``127.0.0.1:50051``."""
    return os.environ.get("A2PR_LEARNER", f"127.0.0.1:{DEFAULT_LEARNER_PORT}")


def default_learner_root() -> Path:
    """``$A2PR_LEARNER_ROOT`` if set, else ``./runs/learner``."""
    return Path(os.environ.get("A2PR_LEARNER_ROOT", "runs/learner"))


def _with_note(text: str, note: str) -> str:
    return f"{text}; {note}" if note else text


def add_learner_address(p: argparse.ArgumentParser) -> None:
    """``--learner HOST:PORT``: the learner a client command talks to."""
    p.add_argument(
        "--learner",
        default=default_learner_address(),
        help=f"learner address HOST:PORT (default: $A2PR_LEARNER or 127.0.0.1:{DEFAULT_LEARNER_PORT})",
    )


def add_learner_client(p: argparse.ArgumentParser) -> None:
    """``--learner`` and the client's TLS and token options (``--tls-ca``, ``--token-file``)."""
    from services.security.cli import add_client_security_arguments

    add_learner_address(p)
    add_client_security_arguments(p)


def add_learner_root(p: argparse.ArgumentParser) -> None:
    """``--root``: the learner's root directory (None: ``default_learner_root()`` when used)."""
    p.add_argument(
        "--root",
        type=Path,
        default=None,
        help="the learner's root: runs, registry and telemetry (default: $A2PR_LEARNER_ROOT or ./runs/learner)",
    )


def add_data_dir(p: argparse.ArgumentParser, note: str = "", help: str | None = None) -> None:
    """``--data-dir``: where datasets are read and made (None: a2pr_core's default directory).
    ``note`` says what the command uses them for; ``help`` replaces the text where the flag
    means something else (say why there)."""
    p.add_argument("--data-dir", type=Path, default=None, help=help or _with_note(DATA_DIR_HELP, note))


def add_metrics_port(
    p: argparse.ArgumentParser, default: int, flag: str = "--metrics-port", whose: str = "Prometheus /metrics"
) -> None:
    """A Prometheus ``/metrics`` port; -1 disables it, 0 picks a free one."""
    p.add_argument(flag, type=int, default=default, help=f"{whose} port (default: {default}; -1 disables; 0 picks one)")


RAY_ADDRESS_HELP = "Ray cluster to join (e.g. 'auto' or HOST:6379)"


def add_ray_address(p: argparse.ArgumentParser, without: str = "start a local one bound to 127.0.0.1") -> None:
    """``--ray-address``: a Ray cluster to join (services.cli.main.preset_local_ray reads it too);
    ``without`` says what the command does when none is given."""
    p.add_argument("--ray-address", default=None, help=f"{RAY_ADDRESS_HELP}; default: {without}")


def add_evaluator_actors(p: argparse.ArgumentParser, flag: str = "--actors", note: str = "") -> None:
    """The evaluator's pool size: Ray actors, one CPU each."""
    p.add_argument(
        flag,
        type=int,
        default=DEFAULT_EVALUATOR_ACTORS,
        help=_with_note(f"evaluator Ray actors, one CPU each (default: {DEFAULT_EVALUATOR_ACTORS})", note),
    )


def add_run_threads(p: argparse.ArgumentParser, note: str = "") -> None:
    """``--run-threads``: the learner trains runs in its own threads."""
    text = (
        "train runs in threads of the learner process instead of one process per run (faster to "
        "start; serving then slows training, and a crash in a run takes the learner down)"
    )
    p.add_argument("--run-threads", action="store_true", help=f"{note}: {text}" if note else text)


def add_no_progress(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def add_json_flag(p: argparse.ArgumentParser, what: str) -> None:
    """``--json``: print ``what`` as JSON instead of text."""
    p.add_argument("--json", action="store_true", help=f"print {what} as JSON")


def add_json_out(p: argparse.ArgumentParser) -> None:
    """``--out FILE`` of a benchmark, which always prints its JSON."""
    p.add_argument("--out", type=Path, default=None, help="also write the JSON here")


def add_png_out(p: argparse.ArgumentParser, default: str) -> None:
    """``--out FILE.png`` of a command that draws one picture."""
    p.add_argument("--out", type=Path, default=Path(default), help=f"PNG to write (default: {default})")


def add_dataset_size(p: argparse.ArgumentParser, default: int | None = None) -> None:
    """``--size``: transitions of a factory dataset (None: the dataset's D4RL size)."""
    shown = "the dataset's D4RL size" if default is None else default
    p.add_argument("--size", type=int, default=default, help=f"transitions per dataset (default: {shown})")


def add_dataset_seed(p: argparse.ArgumentParser) -> None:
    """``--seed``: a factory dataset's generation seed."""
    p.add_argument(
        "--seed", type=int, default=0, help="generation seed; a name and seed give identical arrays (default: 0)"
    )


def add_episodes(p: argparse.ArgumentParser, default: int, per: str) -> None:
    """``--episodes``: deterministic evaluation episodes (each command its own default: what it measures)."""
    p.add_argument(
        "--episodes", type=int, default=default, help=f"deterministic episodes per {per} (default: {default})"
    )


def add_rounds(p: argparse.ArgumentParser, default: int, what: str) -> None:
    """``--rounds``: how many times a benchmark alternates what it compares, in one process."""
    p.add_argument("--rounds", type=int, default=default, help=f"alternations of {what} (default: {default})")


# The experiment suites' trees and profiles (a2pr suite plan | run | commit | report).

SUITE_PROFILES_HELP = (
    "quick (about an hour each here), budget (<= 30 core-hours in all, `a2pr suite plan`) or paper (1M steps, 5 seeds)"
)


def add_suite_profile(p: argparse.ArgumentParser, default: str) -> None:
    """``--profile``; plan and commit default to budget (the committed ledger), run and report to quick."""
    p.add_argument("--profile", default=default, help=f"{SUITE_PROFILES_HELP} (default: {default})")


def add_suite_results(p: argparse.ArgumentParser, note: str = "") -> None:
    """``--results``: the committed results tree, which decides what is finished."""
    p.add_argument(
        "--results",
        type=Path,
        default=Path("results"),
        help=_with_note("results tree: finished cells' small outputs (default: results/)", note),
    )


def add_suite_root(p: argparse.ArgumentParser, note: str = "") -> None:
    """``--root``: the suites' work tree (not committed). Not the learner's ``--root``: a suite
    trains in its own processes, without a learner."""
    p.add_argument(
        "--root",
        type=Path,
        default=Path("suites"),
        help=_with_note("work tree of `a2pr suite run`: run directories and checkpoints (default: suites/)", note),
    )
