"""Option parsers shared by the sub-commands that take hyperparameters (train, submit, up)."""

from __future__ import annotations

import argparse
import json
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
