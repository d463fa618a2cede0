"""Read a run's MCAP segments back (mcap reader + protobuf decoder) and write them as CSV."""

from __future__ import annotations

import csv
import logging
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from google.protobuf import json_format
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

from services.telemetry.mcap_sink import segment_paths

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TelemetryMessage:
    """One decoded message of a run's MCAP file."""

    topic: str
    schema: str
    log_time_ns: int
    message: Any  # the decoded protobuf message


def read_messages(paths: Sequence[Path], topics: Sequence[str] | None = None) -> Iterator[TelemetryMessage]:
    """Decoded messages of the given MCAP files, file by file, in the order they were written.

    Reads the records sequentially, so a file whose writer died (no summary, no footer, maybe
    a torn last record) yields everything up to its last complete record.
    """
    wanted = set(topics) if topics else None
    for path in paths:
        factory = DecoderFactory()
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        decoders: dict[int, Any] = {}
        with open(path, "rb") as fh:
            records = StreamReader(fh, skip_magic=False).records
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    break
                except EndOfFile:
                    log.info("%s: the file ends without a footer (its writer did not finish it)", path)
                    break
                except (McapError, struct.error, ValueError) as exc:
                    log.warning("%s: stopped reading at a damaged record (%s)", path, exc)
                    break
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    channel = channels.get(record.channel_id)
                    if channel is None or (wanted is not None and channel.topic not in wanted):
                        continue
                    decoder = decoders.get(channel.id)
                    if decoder is None:
                        schema = schemas.get(channel.schema_id)
                        decoder = factory.decoder_for(channel.message_encoding, schema)
                        if decoder is None:
                            continue
                        decoders[channel.id] = decoder
                    yield TelemetryMessage(
                        topic=channel.topic,
                        schema=schemas[channel.schema_id].name,
                        log_time_ns=record.log_time,
                        message=decoder(record.data),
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
