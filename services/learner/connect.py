"""The ``a2pr.v1.Learner`` API over the Connect protocol (and gRPC-Web), for browsers.

Browsers cannot speak native gRPC. The learner's web port serves the same API with connectrpc's
WSGI application, generated from ``proto/a2pr/v1/learner.proto`` (``a2pr.v1.learner_connect``):
Connect unary calls are HTTP POSTs of JSON (``application/json``) or binary protobuf, server
streams (``WatchRun``, ``StreamCheckpoints``) are enveloped messages that ``fetch`` reads as
they come; gRPC-Web clients work too.

No call has a second implementation. Each Connect call is dispatched through the very method
handlers the gRPC server runs: the interceptors the gRPC server was given (bearer tokens,
strict decoding), the stream caps (``StreamLimitInterceptor``, one instance for both ports, so
a browser's ``WatchRun`` counts against ``max_streams`` like any other), then
``LearnerServicer`` (control characters, proto -> domain, ``LearnerHandler``, status codes).
``CallContext`` is the ``grpc.ServicerContext`` those handlers see: its ``abort`` raises the
``ConnectError`` of the same code and message, its callbacks run when the HTTP request ends.
A request's bytes reach the handler undecoded, so a caller without a token learns nothing about
parsing, as on the gRPC port; JSON is turned into protobuf bytes first (``json_format``; an
unknown field is refused).
"""

from __future__ import annotations

import logging
import select
import socket
import ssl
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, cast

import grpc
from connectrpc.code import Code
from connectrpc.errors import ConnectError
from google.protobuf import json_format
from google.protobuf.message import Message

from a2pr.v1 import learner_pb2, learner_pb2_grpc
from a2pr.v1.learner_connect import LearnerWSGIApplication
from services.learner.servicer import MAX_DETAILS
from services.security.text import escape_controls

log = logging.getLogger(__name__)

SERVICE = "a2pr.v1.Learner"

#: Protobuf bytes no message parses (a truncated varint): what the handlers get for a request
#: whose JSON did not parse, so that a refusal (token, stream cap) still comes first.
_UNPARSABLE = b"\xff"


def connect_code(code: grpc.StatusCode) -> Code:
    """The Connect code of a gRPC status code (same names; gRPC's CANCELLED is Connect's canceled)."""
    return Code.CANCELED if code is grpc.StatusCode.CANCELLED else Code[code.name]


class Undecoded:
    """A request as the client sent it: protobuf bytes, or JSON text to convert."""

    __slots__ = ("codec", "data")

    def __init__(self, data: bytes, codec: str) -> None:
        self.data, self.codec = data, codec

    def to_binary(self, message_class: type[Message]) -> tuple[bytes, str | None]:
        """(protobuf bytes, None), or (unparsable bytes, why) for JSON that is not a ``message_class``."""
        if self.codec != "json":
            return self.data, None
        message = message_class()
        try:
            json_format.Parse(self.data, message, ignore_unknown_fields=False)
        except (json_format.ParseError, UnicodeDecodeError, ValueError) as exc:
            name = message_class.DESCRIPTOR.name
            why = escape_controls(f"request: not a valid {name} in JSON ({len(self.data)} bytes): {exc}")
            return _UNPARSABLE, why if len(why) <= MAX_DETAILS else f"{why[:MAX_DETAILS]}... ({len(why)} characters)"
        return message.SerializeToString(), None


class _DeferredCodec:
    """A connectrpc codec that encodes responses and leaves requests undecoded (``Undecoded``)."""

    def __init__(self, name: str) -> None:
        self._name = name

    def name(self) -> str:
        return self._name

    def encode(self, message: Message) -> bytes:
        if self._name == "json":
            return json_format.MessageToJson(message, indent=None).encode()
        return message.SerializeToString()

    def decode(self, data: bytes | bytearray, message_class: type[Any]) -> Undecoded:
        return Undecoded(bytes(data), self._name)


@dataclass(frozen=True)
class _Metadatum:
    key: str
    value: str


class _HandlerCallDetails(grpc.HandlerCallDetails):
    def __init__(self, method: str, metadata: tuple[tuple[str, str], ...]) -> None:
        self.method = method
        self.invocation_metadata = metadata


class CallContext:
    """What the gRPC handlers use of ``grpc.ServicerContext``, for one Connect call."""

    def __init__(self, metadata: tuple[tuple[str, str], ...], peer: str, connected: Callable[[], bool]) -> None:
        self._metadata = metadata
        self._peer = peer
        self._connected = connected
        self._callbacks: list[Callable[[], None]] = []
        self._ended = False
        self._lock = threading.Lock()

    @property
    def metadata(self) -> tuple[tuple[str, str], ...]:
        return self._metadata

    def abort(self, code: grpc.StatusCode, details: str) -> None:
        raise ConnectError(connect_code(code), details)

    def is_active(self) -> bool:
        return not self._ended and self._connected()

    def add_callback(self, callback: Callable[[], None]) -> bool:
        with self._lock:
            if self._ended:
                return False
            self._callbacks.append(callback)
            return True

    def invocation_metadata(self) -> tuple[_Metadatum, ...]:
        return tuple(_Metadatum(k, v) for k, v in self._metadata)

    def peer(self) -> str:
        return self._peer

    def time_remaining(self) -> float | None:
        return None

    def end(self) -> None:
        """The call is over: run the callbacks (once), as gRPC does when an RPC terminates."""
        with self._lock:
            if self._ended:
                return
            self._ended = True
            callbacks, self._callbacks = self._callbacks, []
        for callback in callbacks:
            try:
                callback()
            except Exception:  # one failing callback must not keep the others from running
                log.exception("a call's end callback failed")


class _Collector:
    """Stands in for a ``grpc.Server`` to collect the handlers ``add_LearnerServicer_to_server`` adds."""

    def __init__(self) -> None:
        self.generic: list[grpc.GenericRpcHandler] = []

    def add_generic_rpc_handlers(self, handlers: Sequence[grpc.GenericRpcHandler]) -> None:
        self.generic.extend(handlers)

    def add_registered_method_handlers(self, service: str, handlers: dict[str, grpc.RpcMethodHandler]) -> None:
        pass  # the same handlers as the generic ones


class GrpcBridge:
    """Runs a call through the gRPC server's own method handlers and interceptors, in order."""

    def __init__(self, servicer: learner_pb2_grpc.LearnerServicer, interceptors: Sequence[grpc.ServerInterceptor]):
        collector = _Collector()
        learner_pb2_grpc.add_LearnerServicer_to_server(servicer, collector)  # a stand-in for the server
        self._generic = collector.generic
        self._interceptors = tuple(interceptors)

    def _lookup(self, details: grpc.HandlerCallDetails) -> grpc.RpcMethodHandler | None:
        for generic in self._generic:
            handler = generic.service(details)
            if handler is not None:
                return handler
        return None

    def resolve(self, method: str, metadata: tuple[tuple[str, str], ...]) -> grpc.RpcMethodHandler | None:
        """The handler gRPC would run for ``method`` with ``metadata``: interceptors first to last."""

        def at(i: int) -> Callable[[grpc.HandlerCallDetails], grpc.RpcMethodHandler | None]:
            if i == len(self._interceptors):
                return self._lookup
            return lambda d: self._interceptors[i].intercept_service(at(i + 1), d)

        return at(0)(_HandlerCallDetails(method, metadata))

    def _prepare(
        self, name: str, request: Undecoded, input_class: type[Message], context: CallContext
    ) -> tuple[grpc.RpcMethodHandler, Any, str | None]:
        method = f"/{SERVICE}/{name}"
        handler = self.resolve(method, context.metadata)
        if handler is None:
            raise ConnectError(Code.UNIMPLEMENTED, f"{method} is not implemented")
        raw, json_error = request.to_binary(input_class)
        if handler.request_deserializer is None:  # decoded inside (strict decoding), or a refusal
            return handler, raw, json_error
        if json_error is not None:
            raise ConnectError(Code.INVALID_ARGUMENT, json_error)
        try:
            return handler, handler.request_deserializer(raw), None
        except Exception:  # the request's fault, whatever the parser raised
            raise ConnectError(
                Code.INVALID_ARGUMENT, f"request: not a valid {input_class.DESCRIPTOR.name} for {method}"
            ) from None

    def unary(self, name: str, request: Undecoded, input_class: type[Message], context: CallContext) -> Any:
        try:
            handler, message, json_error = self._prepare(name, request, input_class, context)
            assert handler.unary_unary is not None, name  # every unary method of the API
            try:
                return handler.unary_unary(message, cast(grpc.ServicerContext, context))
            except ConnectError as exc:
                raise _with_json_error(exc, json_error) from None
        finally:
            context.end()

    def stream(self, name: str, request: Undecoded, input_class: type[Message], context: CallContext) -> Iterator[Any]:
        try:
            handler, message, json_error = self._prepare(name, request, input_class, context)
            assert handler.unary_stream is not None, name  # every streaming method of the API
            try:
                yield from handler.unary_stream(message, cast(grpc.ServicerContext, context))
            except ConnectError as exc:
                raise _with_json_error(exc, json_error) from None
        finally:
            context.end()  # also when the client went away (the generator is closed)


def _with_json_error(exc: ConnectError, json_error: str | None) -> ConnectError:
    """The JSON parser's reason in place of the protobuf parser's, for a request whose JSON failed."""
    if json_error is not None and exc.code is Code.INVALID_ARGUMENT:
        return ConnectError(Code.INVALID_ARGUMENT, json_error)
    return exc


# The connection of the request a server thread is serving (set by ``ConnectionTracker``), so
# that a stream learns that its browser went away before it next writes.
_current = threading.local()


def _socket_open(sock: socket.socket | None) -> bool:
    """False once the peer closed its end (readable with nothing to read)."""
    if sock is None or isinstance(sock, ssl.SSLSocket):  # TLS: no peeking; the next write tells
        return True
    try:
        readable, _, _ = select.select([sock], [], [], 0)
        if not readable:
            return True
        return sock.recv(1, socket.MSG_PEEK) != b""
    except (OSError, ValueError):  # closed or reset under us
        return False


def set_connection(sock: socket.socket | None) -> None:
    """The connection this thread now serves (None: none known)."""
    _current.socket = sock


def current_connection_open() -> bool:
    return _socket_open(getattr(_current, "socket", None))


class ConnectLearner:
    """The generated ``LearnerSync`` service: every method goes through ``GrpcBridge``."""

    def __init__(self, bridge: GrpcBridge) -> None:
        self.bridge = bridge

    @staticmethod
    def _context(ctx: Any) -> CallContext:
        headers = ctx.request_headers
        metadata = tuple((k.lower(), v) for k, v in headers.items() if k.lower() in ("authorization", "user-agent"))
        return CallContext(metadata, f"connect:{ctx.client_address or 'unknown'}", current_connection_open)

    def start_training(self, request: Any, ctx: Any) -> learner_pb2.Run:
        return self.bridge.unary("StartTraining", request, learner_pb2.StartTrainingRequest, self._context(ctx))

    def stop_training(self, request: Any, ctx: Any) -> learner_pb2.Run:
        return self.bridge.unary("StopTraining", request, learner_pb2.StopTrainingRequest, self._context(ctx))

    def get_run(self, request: Any, ctx: Any) -> learner_pb2.Run:
        return self.bridge.unary("GetRun", request, learner_pb2.GetRunRequest, self._context(ctx))

    def list_runs(self, request: Any, ctx: Any) -> learner_pb2.ListRunsResponse:
        return self.bridge.unary("ListRuns", request, learner_pb2.ListRunsRequest, self._context(ctx))

    def watch_run(self, request: Any, ctx: Any) -> Iterator[learner_pb2.RunEvent]:
        return self.bridge.stream("WatchRun", request, learner_pb2.WatchRunRequest, self._context(ctx))

    def stream_checkpoints(self, request: Any, ctx: Any) -> Iterator[learner_pb2.CheckpointChunk]:
        return self.bridge.stream(
            "StreamCheckpoints", request, learner_pb2.StreamCheckpointsRequest, self._context(ctx)
        )

    def report_evaluation(self, request: Any, ctx: Any) -> learner_pb2.ReportEvaluationResponse:
        return self.bridge.unary("ReportEvaluation", request, learner_pb2.ReportEvaluationRequest, self._context(ctx))

    def list_evaluations(self, request: Any, ctx: Any) -> learner_pb2.ListEvaluationsResponse:
        return self.bridge.unary("ListEvaluations", request, learner_pb2.ListEvaluationsRequest, self._context(ctx))


def connect_application(bridge: GrpcBridge, read_max_bytes: int) -> LearnerWSGIApplication:
    """connectrpc's WSGI application of the Learner service over ``bridge``; requests larger than
    ``read_max_bytes`` (the gRPC port's limit) are RESOURCE_EXHAUSTED, as there."""
    return LearnerWSGIApplication(
        ConnectLearner(bridge),
        read_max_bytes=read_max_bytes,
        codecs=[_DeferredCodec("proto"), _DeferredCodec("json")],
    )
