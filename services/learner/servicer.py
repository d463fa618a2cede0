"""The ``a2pr.v1.Learner`` gRPC servicer: proto -> handler -> proto, nothing else.

Every string of a request is checked for control characters first (``services.security.text``:
TextError -> INVALID_ARGUMENT naming the field), and every status message has its control
characters escaped.

Domain exceptions become status codes here, at the edge: InvalidArgument -> INVALID_ARGUMENT,
NotFound -> NOT_FOUND, ResourceExhausted -> RESOURCE_EXHAUSTED, and an undecodable field
(serde.DecodeError, e.g. an unknown enum value) -> INVALID_ARGUMENT; storage that refuses a
write (registry.StorageError, or an OSError of the disk) -> RESOURCE_EXHAUSTED when the disk is
full, UNAVAILABLE otherwise, naming the file as ``<root>/...``; anything unexpected is logged
and INTERNAL, and the server keeps serving.
"""

from __future__ import annotations

import errno
import functools
import logging
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import grpc

from a2pr.v1 import learner_pb2, learner_pb2_grpc
from services import serde
from services.learner.handler import InvalidArgument, LearnerHandler, NotFound, ResourceExhausted
from services.learner.registry import StorageError, is_storage_full
from services.security.text import TextError, check_request_text, escape_controls

log = logging.getLogger(__name__)

F = TypeVar("F", bound=Callable[..., Any])

_CODES: tuple[tuple[type[Exception], grpc.StatusCode], ...] = (
    (InvalidArgument, grpc.StatusCode.INVALID_ARGUMENT),
    (NotFound, grpc.StatusCode.NOT_FOUND),
    (ResourceExhausted, grpc.StatusCode.RESOURCE_EXHAUSTED),
    (serde.DecodeError, grpc.StatusCode.INVALID_ARGUMENT),
    (TextError, grpc.StatusCode.INVALID_ARGUMENT),
)


# A status message travels in the trailing metadata (8 KiB by default): a longer one would turn
# the answer into RESOURCE_EXHAUSTED on the client. Messages are cut well below that.
MAX_DETAILS = 1024


def _details(exc: Exception | str) -> str:
    """A status message: control characters escaped (``\\x00``), cut to MAX_DETAILS."""
    text = escape_controls(str(exc))
    return text if len(text) <= MAX_DETAILS else f"{text[:MAX_DETAILS]}... ({len(text)} characters)"


# OS errors of the storage that are not "full": the disk or its file system is failing.
_UNAVAILABLE_ERRNOS = frozenset({errno.EIO, errno.EROFS})


def _storage_status(exc: Exception) -> tuple[grpc.StatusCode, str] | None:
    """The status of a storage failure (None: not one): RESOURCE_EXHAUSTED for a full disk,
    UNAVAILABLE for another refusal of the storage; the message names the file."""
    if isinstance(exc, StorageError):
        return (grpc.StatusCode.RESOURCE_EXHAUSTED if exc.full else grpc.StatusCode.UNAVAILABLE), str(exc)
    if isinstance(exc, OSError) and (is_storage_full(exc) or exc.errno in _UNAVAILABLE_ERRNOS):
        what = "the disk is full" if is_storage_full(exc) else "storage unavailable"
        where = f"cannot write {exc.filename}" if exc.filename else "cannot write"
        code = grpc.StatusCode.RESOURCE_EXHAUSTED if is_storage_full(exc) else grpc.StatusCode.UNAVAILABLE
        return code, f"{what}: {where} ({exc.strerror or exc})"
    return None


def _abort(context: grpc.ServicerContext, exc: Exception, client_text: Callable[[str], str]) -> None:
    """Abort the call with ``exc``'s status; ``client_text`` takes server paths out of a message."""
    for kind, code in _CODES:
        if isinstance(exc, kind):
            context.abort(code, _details(exc))
    storage = _storage_status(exc)
    if storage is not None:
        code, message = storage
        log.warning("refused a call, %s", message)  # one line: the server's own path, no traceback
        context.abort(code, _details(client_text(message)))
    log.exception("unexpected error in the learner servicer")
    context.abort(grpc.StatusCode.INTERNAL, f"internal error: {type(exc).__name__}")


def _unary(method: F) -> F:
    @functools.wraps(method)
    def wrapper(self: Any, request: Any, context: grpc.ServicerContext) -> Any:
        try:
            check_request_text(request)  # every string of the request, before the handler sees it
            return method(self, request, context)
        except Exception as exc:  # any failure is mapped to a status code
            _abort(context, exc, self.handler.client_text)

    return wrapper  # type: ignore[return-value]  # the wrapper has the wrapped method's signature


def _stream(method: F) -> F:
    @functools.wraps(method)
    def wrapper(self: Any, request: Any, context: grpc.ServicerContext) -> Iterator[Any]:
        try:
            check_request_text(request)
            yield from method(self, request, context)
        except Exception as exc:  # any failure is mapped to a status code
            _abort(context, exc, self.handler.client_text)

    return wrapper  # type: ignore[return-value]  # the wrapper has the wrapped method's signature


class LearnerServicer(learner_pb2_grpc.LearnerServicer):
    """Adapts ``LearnerHandler`` to gRPC."""

    def __init__(self, handler: LearnerHandler) -> None:
        self.handler = handler

    @_unary
    def StartTraining(
        self, request: learner_pb2.StartTrainingRequest, context: grpc.ServicerContext
    ) -> learner_pb2.Run:
        if not request.HasField("spec"):
            raise InvalidArgument("spec", "required")
        run = self.handler.start_training(serde.training_spec_from_proto(request.spec))
        return serde.run_to_proto(run)

    @_unary
    def StopTraining(self, request: learner_pb2.StopTrainingRequest, context: grpc.ServicerContext) -> learner_pb2.Run:
        return serde.run_to_proto(self.handler.stop_training(request.run_id))

    @_unary
    def GetRun(self, request: learner_pb2.GetRunRequest, context: grpc.ServicerContext) -> learner_pb2.Run:
        return serde.run_to_proto(self.handler.get_run(request.run_id))

    @_unary
    def ListRuns(
        self, request: learner_pb2.ListRunsRequest, context: grpc.ServicerContext
    ) -> learner_pb2.ListRunsResponse:
        states = [serde.run_state_from_proto(s, f"states[{i}]") for i, s in enumerate(request.states)]
        runs, token = self.handler.list_runs(states, request.page_size, request.page_token)
        return learner_pb2.ListRunsResponse(runs=[serde.run_to_proto(r) for r in runs], next_page_token=token)

    @_stream
    def WatchRun(
        self, request: learner_pb2.WatchRunRequest, context: grpc.ServicerContext
    ) -> Iterator[learner_pb2.RunEvent]:
        for event in self.handler.watch_run(
            request.run_id, request.include_history, context.is_active, context.add_callback
        ):
            yield serde.run_event_to_proto(event)

    @_stream
    def StreamCheckpoints(
        self, request: learner_pb2.StreamCheckpointsRequest, context: grpc.ServicerContext
    ) -> Iterator[learner_pb2.CheckpointChunk]:
        chunks = self.handler.stream_checkpoints(
            request.run_id,
            request.from_step,
            request.existing_only,
            request.latest_only,
            context.is_active,
            context.add_callback,
        )
        for chunk in chunks:
            yield serde.checkpoint_chunk_to_proto(chunk)

    @_unary
    def ReportEvaluation(
        self, request: learner_pb2.ReportEvaluationRequest, context: grpc.ServicerContext
    ) -> learner_pb2.ReportEvaluationResponse:
        results = [serde.eval_result_from_proto(r, f"results[{i}]") for i, r in enumerate(request.results)]
        recorded, duplicates = self.handler.report_evaluation(request.run_id, results, list(request.skipped_steps))
        return learner_pb2.ReportEvaluationResponse(recorded=recorded, duplicates=duplicates)

    @_unary
    def ListEvaluations(
        self, request: learner_pb2.ListEvaluationsRequest, context: grpc.ServicerContext
    ) -> learner_pb2.ListEvaluationsResponse:
        results, skipped, token = self.handler.list_evaluations(
            request.run_id, request.from_step, request.page_size, request.page_token
        )
        return learner_pb2.ListEvaluationsResponse(
            results=[serde.eval_result_to_proto(r) for r in results], skipped_steps=skipped, next_page_token=token
        )
