"""A small typed client of the learner, used by the CLI and the evaluator.

Methods take and return ``services.records`` objects; gRPC errors surface as ``grpc.RpcError``
(``.code()``, ``.details()``). ``stream_checkpoints`` reassembles chunks into whole files and
checks their size and SHA-256.
"""

from __future__ import annotations

import builtins  # builtins.list: in the class, after its method list(), "list" names that method
import dataclasses
import hashlib
from collections.abc import Generator, Iterable, Iterator, Mapping, Sequence
from typing import Any

import grpc

from a2pr.v1 import learner_pb2, learner_pb2_grpc
from services import serde
from services.records import (
    CheckpointBlob,
    EvalResult,
    RunEvent,
    RunInfo,
    RunState,
    TrainingSpec,
    eval_result_from_report,
)

MAX_MESSAGE_BYTES = 4 * 1024 * 1024


class CheckpointStreamError(RuntimeError):
    """The chunks of a checkpoint did not add up (out of order, wrong size or digest)."""


class LearnerClient:
    """Talks to one learner at ``address`` ("host:port")."""

    def __init__(
        self,
        address: str,
        timeout: float = 30.0,
        channel: grpc.Channel | None = None,
        tls_ca: str | None = None,
        token_file: str | None = None,
    ) -> None:
        """``tls_ca`` (else ``$A2PR_TLS_CA``): verify a TLS learner against this CA; the bearer
        token comes from ``token_file`` or the environment (``services.security``)."""
        from services.security.tls import client_channel_from_env

        self.address = address
        self.timeout = timeout
        self._channel = channel or client_channel_from_env(address, tls_ca=tls_ca, token_file=token_file)
        self._stub = learner_pb2_grpc.LearnerStub(self._channel)

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> LearnerClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait_ready(self, timeout: float = 10.0) -> None:
        """Block until the channel is connected (raises grpc.FutureTimeoutError)."""
        grpc.channel_ready_future(self._channel).result(timeout=timeout)

    # ------------------------------------------------------------------------------ runs

    def start_training(self, spec: TrainingSpec) -> RunInfo:
        request = learner_pb2.StartTrainingRequest(spec=serde.training_spec_to_proto(spec))
        return serde.run_from_proto(self._stub.StartTraining(request, timeout=self.timeout))

    def start(self, algorithm: str, task: str, steps: int, **fields: Any) -> RunInfo:
        """Shorthand: ``client.start("a2pr", "hopper-medium", 1000, dataset=..., overrides={...})``."""
        if "noise_sigmas" in fields:
            fields["noise_sigmas"] = tuple(fields["noise_sigmas"])
        return self.start_training(TrainingSpec(algorithm=algorithm, task=task, steps=steps, **fields))

    def stop(self, run_id: str) -> RunInfo:
        request = learner_pb2.StopTrainingRequest(run_id=run_id)
        return serde.run_from_proto(self._stub.StopTraining(request, timeout=self.timeout))

    def get(self, run_id: str) -> RunInfo:
        return serde.run_from_proto(self._stub.GetRun(learner_pb2.GetRunRequest(run_id=run_id), timeout=self.timeout))

    def list(self, states: Sequence[RunState] = (), page_size: int = 0) -> list[RunInfo]:
        """Every run (all pages), newest first."""
        runs: list[RunInfo] = []
        token = ""
        while True:
            request = learner_pb2.ListRunsRequest(
                states=[serde.run_state_to_proto(s) for s in states], page_size=page_size, page_token=token
            )
            response = self._stub.ListRuns(request, timeout=self.timeout)
            runs.extend(serde.run_from_proto(r) for r in response.runs)
            token = response.next_page_token
            if not token:
                return runs

    def evaluations(
        self, run_id: str, from_step: int = 0, page_size: int = 0
    ) -> tuple[builtins.list[EvalResult], builtins.list[int]]:
        """Every recorded result of the run with step >= from_step (all pages), in (step, kind,
        noise_sigma) order, and the checkpoint steps evaluators skipped."""
        results: list[EvalResult] = []
        skipped: list[int] = []
        token = ""
        while True:
            request = learner_pb2.ListEvaluationsRequest(
                run_id=run_id, from_step=from_step, page_size=page_size, page_token=token
            )
            response = self._stub.ListEvaluations(request, timeout=self.timeout)
            results.extend(
                serde.eval_result_from_proto(r, f"results[{len(results) + i}]") for i, r in enumerate(response.results)
            )
            skipped.extend(response.skipped_steps)
            token = response.next_page_token
            if not token:
                return results, skipped

    # ----------------------------------------------------------------------------- streams

    def watch(
        self, run_id: str, include_history: bool = False, timeout: float | None = None
    ) -> Generator[RunEvent, None, None]:
        """Events of the run until it ends (``timeout``: overall deadline of the stream)."""
        request = learner_pb2.WatchRunRequest(run_id=run_id, include_history=include_history)
        call = self._stub.WatchRun(request, timeout=timeout)
        try:
            for msg in call:
                yield serde.run_event_from_proto(msg)
        finally:
            call.cancel()

    def stream_checkpoints(
        self,
        run_id: str,
        from_step: int = 0,
        existing_only: bool = False,
        latest_only: bool = False,
        timeout: float | None = None,
    ) -> Generator[CheckpointBlob, None, None]:
        """Whole checkpoint files of the run, step >= from_step, as they are written; ends when
        the run has ended and its last checkpoint was sent. Cancel by closing the iterator."""
        request = learner_pb2.StreamCheckpointsRequest(
            run_id=run_id, from_step=from_step, existing_only=existing_only, latest_only=latest_only
        )
        call = self._stub.StreamCheckpoints(request, timeout=timeout)
        try:
            yield from reassemble_checkpoints(serde.checkpoint_chunk_from_proto(m) for m in call)
        finally:
            call.cancel()

    # -------------------------------------------------------------------------- evaluation

    def report(
        self,
        run_id: str,
        results: Iterable[EvalResult | Any] = (),
        skipped_steps: Sequence[int] = (),
        evaluator: str = "",
    ) -> tuple[int, int]:
        """Report results (``EvalResult`` or the core's ``EvalReport``) and skipped checkpoint
        steps; returns (newly recorded, duplicates). ``evaluator`` names the reporter on results
        that do not name one."""
        converted = [
            (dataclasses.replace(r, evaluator=evaluator) if evaluator and not r.evaluator else r)
            if isinstance(r, EvalResult)
            else eval_result_from_report(r, evaluator)
            for r in results
        ]
        request = learner_pb2.ReportEvaluationRequest(
            run_id=run_id,
            results=[serde.eval_result_to_proto(r) for r in converted],
            skipped_steps=list(skipped_steps),
        )
        response = self._stub.ReportEvaluation(request, timeout=self.timeout)
        return response.recorded, response.duplicates


def reassemble_checkpoints(chunks: Iterable[Any]) -> Iterator[CheckpointBlob]:
    """Whole files from a stream of ``services.records.CheckpointChunk``."""
    parts: list[bytes] = []
    first: Any = None
    digest = hashlib.sha256()
    size = 0
    for chunk in chunks:
        if chunk.offset == 0:
            parts, first, digest, size = [], chunk, hashlib.sha256(), 0
        elif first is None or chunk.step != first.step or chunk.offset != size:
            raise CheckpointStreamError(
                f"checkpoint chunk out of order: step {chunk.step} offset {chunk.offset}, expected offset {size}"
            )
        parts.append(chunk.data)
        digest.update(chunk.data)
        size += len(chunk.data)
        if chunk.last:
            if size != chunk.total_size or (chunk.sha256 and digest.hexdigest() != chunk.sha256):
                raise CheckpointStreamError(
                    f"checkpoint {chunk.step}: got {size} bytes (sha256 {digest.hexdigest()}), "
                    f"expected {chunk.total_size} bytes (sha256 {chunk.sha256})"
                )
            yield CheckpointBlob(
                step=chunk.step,
                data=b"".join(parts),
                info=first.info,
                skipped_steps=tuple(first.skipped_steps),
                final=chunk.final,
                sha256=digest.hexdigest(),
            )
            parts, first = [], None


def overrides_from_pairs(pairs: Sequence[str]) -> Mapping[str, Any]:
    """``["w2=0.4", "variant=paper", "use_epbl=false"]`` -> ``{"w2": 0.4, "variant": "paper", "use_epbl": False}``."""
    import json

    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"override {pair!r}: expected KEY=VALUE")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out
