"""Free text from clients: no control characters in, none echoed raw out.

Every string a request to ``a2pr.v1.Learner`` carries (run ids, page tokens, a spec's algorithm,
task and dataset, each override's key and every string inside its value, an evaluation's
``evaluator`` and the names of its ``extra`` figures) is checked here, once, before the
handler sees the request (``services/learner/servicer.py``). A control character is refused
with ``TextError`` (INVALID_ARGUMENT) naming the field: Unicode's category Cc (C0
U+0000..U+001F, DEL U+007F, C1 U+0080..U+009F) and the line and paragraph separators U+2028 and
U+2029, which end a line in logs and terminals as a newline does. Names in this API are one
line of text, so tab and newline are refused too.

``escape_controls`` writes such characters as ``\\xNN`` or ``\\uNNNN``; every status message the
learner sends passes through it, so no message echoes raw control bytes, whatever put them there.
"""

from __future__ import annotations

import re
from collections.abc import Iterator

from google.protobuf import struct_pb2
from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import Message

_CONTROL = re.compile("[\x00-\x1f\x7f-\x9f\u2028\u2029]")
_MAX_QUOTED = 80


class TextError(ValueError):
    """A request string holds a control character; ``field`` names where."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


def escape_controls(text: str) -> str:
    """``text`` with every control character written as ``\\xNN`` (up to U+00FF) or ``\\uNNNN``."""
    return _CONTROL.sub(
        lambda m: f"\\x{ord(m.group()):02x}" if ord(m.group()) < 0x100 else f"\\u{ord(m.group()):04x}", text
    )


def quote(text: str, limit: int = _MAX_QUOTED) -> str:
    """``text`` quoted for a message: repr-like quotes, control characters escaped, cut to
    ``limit`` characters plus its length."""
    body = escape_controls(text[:limit]).replace("'", "\\'")
    return f"'{body}'" if len(text) <= limit else f"'{body}'... ({len(text)} characters)"


def check_text(field: str, value: str) -> None:
    """Refuse ``value`` if it holds a control character, naming ``field`` and where."""
    m = _CONTROL.search(value)
    if m is not None:
        raise TextError(
            field,
            f"control character U+{ord(m.group()):04X} at position {m.start()} of {quote(value)}; free text may "
            "not hold control characters (U+0000..U+001F, U+007F..U+009F, U+2028, U+2029)",
        )


def check_request_text(message: Message, prefix: str = "") -> None:
    """Check every string of a request message (nested messages, repeated fields, map keys
    and values, ``google.protobuf.Struct`` keys and string values); the first control
    character raises ``TextError`` naming its field as the handler names fields
    (``spec.overrides.w2``, ``results[0].extra``, ``results[0].evaluator``)."""
    for field, value in _strings(message, prefix):
        check_text(field, value)


def _name(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _strings(message: Message, prefix: str) -> Iterator[tuple[str, str]]:
    """(field, text) for every string under ``message``; a map or Struct key is reported on
    the map's own field (its key may be the bad part), a value on ``map.key``."""
    if isinstance(message, struct_pb2.Struct):
        for key, value in message.fields.items():
            yield prefix, key
            yield from _value_strings(value, f"{prefix}.{escape_controls(key)[:_MAX_QUOTED]}")
        return
    for field, value in message.ListFields():
        name = _name(prefix, field.name)
        if field.message_type is not None and field.message_type.GetOptions().map_entry:
            key_field, value_field = (
                field.message_type.fields_by_name["key"],
                field.message_type.fields_by_name["value"],
            )
            for key in value:
                if key_field.type == FieldDescriptor.TYPE_STRING:
                    yield name, key
                item_name = f"{name}[{quote(key) if isinstance(key, str) else key}]"
                if value_field.type == FieldDescriptor.TYPE_STRING:
                    yield item_name, value[key]
                elif value_field.type == FieldDescriptor.TYPE_MESSAGE:
                    yield from _strings(value[key], item_name)
        elif field.is_repeated:
            for i, item in enumerate(value):
                if field.type == FieldDescriptor.TYPE_STRING:
                    yield f"{name}[{i}]", item
                elif field.type == FieldDescriptor.TYPE_MESSAGE:
                    yield from _strings(item, f"{name}[{i}]")
        elif field.type == FieldDescriptor.TYPE_STRING:
            yield name, value
        elif field.type == FieldDescriptor.TYPE_MESSAGE:
            yield from _strings(value, name)


def _value_strings(value: struct_pb2.Value, name: str) -> Iterator[tuple[str, str]]:
    kind = value.WhichOneof("kind")
    if kind == "string_value":
        yield name, value.string_value
    elif kind == "struct_value":
        yield from _strings(value.struct_value, name)
    elif kind == "list_value":
        for i, item in enumerate(value.list_value.values):
            yield from _value_strings(item, f"{name}[{i}]")
