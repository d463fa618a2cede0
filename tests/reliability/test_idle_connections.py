"""Connections that do nothing are closed: 200 idle TCP connections against ``a2pr learner serve``.

Half of them send nothing, half only the 24-byte HTTP/2 preface; one more is a real gRPC
channel that made a call and went quiet. With the learner's handshake timeout and idle limit
set short (2 s and 3 s), the learner closes every one of them and its descriptor count falls
back to where it was (``/proc/PID/fd``). Figures are printed (``pytest -s``).
"""

from __future__ import annotations

import os
import socket
import time

import grpc

from a2pr.v1 import learner_pb2, learner_pb2_grpc

PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"


def _fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def _closed_by_peer(sock: socket.socket) -> bool:
    try:
        while True:
            if sock.recv(65536) == b"":
                return True
    except BlockingIOError:
        return False
    except OSError:
        return True


def test_idle_connections_are_closed_after_the_handshake_timeout_and_the_idle_limit(learner_proc) -> None:
    learner = learner_proc(args=["--handshake-timeout", "2", "--max-connection-idle", "3"], metrics=False)
    host, port = learner.address.rsplit(":", 1)
    channel = grpc.insecure_channel(learner.address)
    learner_pb2_grpc.LearnerStub(channel).ListRuns(learner_pb2.ListRunsRequest(), timeout=30)
    time.sleep(0.5)
    before = _fds(learner.pid)
    socks = []
    try:
        for i in range(200):
            s = socket.create_connection((host, int(port)), timeout=10)
            if i % 2:
                s.sendall(PREFACE)
            s.setblocking(False)
            socks.append(s)
        time.sleep(0.5)
        held = _fds(learner.pid)
        started = time.monotonic()
        closed: dict[int, float] = {}
        while len(closed) < len(socks) and time.monotonic() - started < 30:
            for i, s in enumerate(socks):
                if i not in closed and _closed_by_peer(s):
                    closed[i] = time.monotonic() - started
            time.sleep(0.2)
        # The quiet channel is closed by the idle limit (GOAWAY): the learner lets go of it too.
        deadline = time.monotonic() + 10
        while _fds(learner.pid) > before - 1 and time.monotonic() < deadline:
            time.sleep(0.2)
        after = _fds(learner.pid)
        print(
            f"\nlearner fds: {before} before, {held} with 200 idle connections open, {after} after; "
            f"closed by the learner: {len(closed)}/200, the last after {max(closed.values(), default=0):.1f} s"
        )
        assert len(closed) == 200, f"{200 - len(closed)} connections still open after 30 s"
        assert held >= before + 200
        assert after <= before - 1, (before, held, after)  # the 200, and the quiet channel's own
        # A client whose connection was closed for idleness just reconnects on its next call.
        learner_pb2_grpc.LearnerStub(channel).ListRuns(learner_pb2.ListRunsRequest(), timeout=30)
    finally:
        for s in socks:
            s.close()
        channel.close()
