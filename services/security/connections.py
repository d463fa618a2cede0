"""How long the learner keeps a connection that does nothing: gRPC core's keepalive and idle options.

Without them, a TCP connection that never completes its HTTP/2 handshake is held for gRPC's
120 s handshake timeout, and one that completed it (a client that made a call and went quiet,
or a peer that vanished without closing) is held forever: each costs the learner a file
descriptor. ``ConnectionLimits`` is the one definition of the limits, with their defaults and
docs; ``a2pr learner serve`` and ``a2pr up`` take each as a flag (``add_connection_arguments``)
and ``serve`` turns them into gRPC channel arguments (``grpc_options``). What each does:

- ``handshake_timeout_s`` (``grpc.server_handshake_timeout_ms``): a connection must send the
  HTTP/2 preface and its SETTINGS within this time (a raw TCP connection, or one that sent only
  the 24-byte preface, is closed then). A real client does it in milliseconds.
- ``max_connection_idle_s`` (``grpc.max_connection_idle_ms``): a connection with no call open
  for this long gets a GOAWAY and is closed; a gRPC client reconnects by itself on its next call.
  A connection that holds a stream (WatchRun, StreamCheckpoints) is never idle.
- ``max_connection_age_s`` (``grpc.max_connection_age_ms``): after this long a connection gets a
  GOAWAY: its open calls go on to their end (gRPC's grace is unbounded), new calls reconnect.
- ``keepalive_time_s`` / ``keepalive_timeout_s`` (``grpc.keepalive_time_ms``,
  ``grpc.keepalive_timeout_ms``): the server pings a connection quiet for ``keepalive_time_s``
  and closes it when the ping is not answered within ``keepalive_timeout_s``: a peer that went
  away without closing (a crashed host, a cut network) frees its streams' slots. Pings go on
  while no data flows (``grpc.http2.max_pings_without_data`` 0), which is when they matter.

Fixed, not flags: a client may ping at most every 10 s without data
(``grpc.http2.min_recv_ping_interval_without_data_ms``); two pings faster than that
(``grpc.http2.max_ping_strikes``) get a GOAWAY.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from typing import Any

MIN_CLIENT_PING_INTERVAL_MS = 10_000
MAX_PING_STRIKES = 2


@dataclasses.dataclass(frozen=True)
class ConnectionLimits:
    """The learner's limits on connections that do nothing (seconds; 0 turns a limit off)."""

    handshake_timeout_s: float = dataclasses.field(
        default=10.0,
        metadata={
            "option": "grpc.server_handshake_timeout_ms",
            "help": "close a connection that has not completed its HTTP/2 handshake within this time",
        },
    )
    max_connection_idle_s: float = dataclasses.field(
        default=300.0,
        metadata={
            "option": "grpc.max_connection_idle_ms",
            "help": "close a connection with no call open for this long (clients reconnect on their next call)",
        },
    )
    max_connection_age_s: float = dataclasses.field(
        default=3600.0,
        metadata={
            "option": "grpc.max_connection_age_ms",
            "help": "send a connection this old a GOAWAY: its open calls go on, new ones reconnect",
        },
    )
    keepalive_time_s: float = dataclasses.field(
        default=60.0,
        metadata={
            "option": "grpc.keepalive_time_ms",
            "help": "ping a connection that has been quiet this long",
        },
    )
    keepalive_timeout_s: float = dataclasses.field(
        default=20.0,
        metadata={
            "option": "grpc.keepalive_timeout_ms",
            "help": "close a connection whose ping is not answered within this time",
        },
    )

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and 0 <= value <= 86_400 * 365):
                raise ValueError(f"{f.name}: expected seconds in [0, 31536000] (0: off), got {value!r}")

    def grpc_options(self) -> list[tuple[str, Any]]:
        """gRPC server channel arguments (a limit of 0 is left at gRPC's own default)."""
        options: list[tuple[str, Any]] = []
        for f in dataclasses.fields(self):
            seconds = getattr(self, f.name)
            if seconds > 0:
                options.append((f.metadata["option"], max(1, round(seconds * 1000))))
        options += [
            ("grpc.http2.max_pings_without_data", 0),
            ("grpc.http2.min_recv_ping_interval_without_data_ms", MIN_CLIENT_PING_INTERVAL_MS),
            ("grpc.http2.max_ping_strikes", MAX_PING_STRIKES),
        ]
        return options


#: The defaults, as ``serve`` takes them.
DEFAULT_CONNECTION_LIMITS = ConnectionLimits()


def _flag(name: str) -> str:
    return "--" + name.removesuffix("_s").replace("_", "-")


def add_connection_arguments(p: argparse.ArgumentParser) -> None:
    """One flag per ``ConnectionLimits`` field (``--max-connection-idle SECONDS``, ...)."""
    for f in dataclasses.fields(ConnectionLimits):
        p.add_argument(
            _flag(f.name),
            dest=f.name,
            type=float,
            default=f.default,
            metavar="SECONDS",
            help=f"{f.metadata['help']} (default: %(default)g; 0: gRPC's default; docs/reliability.md)",
        )


def connection_limits_from_args(args: argparse.Namespace) -> ConnectionLimits:
    return ConnectionLimits(**{f.name: getattr(args, f.name) for f in dataclasses.fields(ConnectionLimits)})
