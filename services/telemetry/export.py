"""Read a run's MCAP segments back (mcap reader + protobuf decoder) and write them as CSV."""

from __future__ import annotations

import csv
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from google.protobuf import json_format
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from services.telemetry.mcap_sink import segment_paths


@dataclass(frozen=True)
class TelemetryMessage:
    """One decoded message of a run's MCAP file."""

    topic: str
    schema: str
    log_time_ns: int
    message: Any  # the decoded protobuf message


def read_messages(paths: Sequence[Path], topics: Sequence[str] | None = None) -> Iterator[TelemetryMessage]:
    """Decoded messages of the given MCAP files, file by file, in log-time order within each."""
    for path in paths:
        with open(path, "rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            for schema, channel, message, decoded in reader.iter_decoded_messages(
                topics=list(topics) if topics else None, log_time_order=True
            ):
                yield TelemetryMessage(
                    topic=channel.topic,
                    schema=schema.name if schema else "",
                    log_time_ns=message.log_time,
                    message=decoded,
                )


def read_run(run_dir: Path, topics: Sequence[str] | None = None) -> Iterator[TelemetryMessage]:
    """Decoded messages of every MCAP segment of a run directory."""
    return read_messages(segment_paths(run_dir), topics)


def flatten(message: Any) -> dict[str, Any]:
    """A protobuf message as one flat row: nested fields joined with dots, lists as ';'-joined."""
    data = json_format.MessageToDict(message, preserving_proto_field_name=True)
    row: dict[str, Any] = {}

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                walk(f"{prefix}.{k}" if prefix else k, v)
        elif isinstance(value, list):
            row[prefix] = ";".join(str(v) for v in value)
        else:
            row[prefix] = value

    walk("", data)
    return row


def export_csv(run_dir: Path, out: TextIO, topics: Sequence[str] | None = None) -> int:
    """Write every message of a run as one CSV row (columns: topic, log_time_ns, then the union
    of the flattened fields, sorted). Returns the number of rows."""
    rows = []
    for m in read_run(run_dir, topics):
        row = {"topic": m.topic, "log_time_ns": m.log_time_ns}
        row.update(flatten(m.message))
        rows.append(row)
    fields = sorted({k for r in rows for k in r} - {"topic", "log_time_ns"})
    first = ["step"] if "step" in fields else []
    columns = ["topic", "log_time_ns", *first, *[f for f in fields if f != "step"]]
    writer = csv.DictWriter(out, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return len(rows)
