"""The browser-callable port (Connect protocol) shares the gRPC port's validation, auth and limits:
the same bad requests sent through both get the same status codes, and the same messages.

A real learner on 127.0.0.1 with a read and a write token and strict decoding (what ``a2pr
learner serve`` installs), its gRPC port called through the generated stubs and its web port
over plain HTTP as a browser calls it: JSON or binary protobuf POSTs, and Connect server streams
read envelope by envelope.
"""

from __future__ import annotations

import http.client
import json
import struct
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import pytest

from a2pr.v1 import learner_pb2, learner_pb2_grpc, telemetry_pb2
from services.security.auth import BearerClientInterceptor, TokenInterceptor, Tokens
from services.security.decoding import StrictDecodingInterceptor

READ, WRITE = "read-token-0123456789abcdef", "write-token-0123456789abcdef"
MAX_STREAMS = 2  # serve(max_workers=10): 10 - 8 streams that hold a thread, on both ports together


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    import h5py

    from services.learner.server import serve
    from tests.services.conftest import tiny_hopper_arrays

    data_dir = tmp_path_factory.mktemp("connect-data")
    with h5py.File(data_dir / "tiny-hopper.hdf5", "w") as f:
        for k, v in tiny_hopper_arrays().items():
            f[k] = v
    server = serve(
        port=0,
        root_dir=tmp_path_factory.mktemp("connect-root"),
        metrics_port=None,
        data_dir=data_dir,
        web_port=0,
        max_workers=10,
        interceptors=[TokenInterceptor(Tokens(READ, WRITE)), StrictDecodingInterceptor()],
    )
    channels = {
        token: grpc.intercept_channel(grpc.insecure_channel(server.address), BearerClientInterceptor(token))
        for token in (READ, WRITE)
    }
    bare = grpc.insecure_channel(server.address)
    try:
        yield {
            "server": server,
            "url": server.web_url,
            "write": learner_pb2_grpc.LearnerStub(channels[WRITE]),
            "read": learner_pb2_grpc.LearnerStub(channels[READ]),
            "bare": bare,
            "channel": channels[WRITE],
        }
    finally:
        for channel in (*channels.values(), bare):
            channel.close()
        server.stop()


def _spec(**fields: Any) -> telemetry_pb2.TrainingSpec:
    overrides = fields.pop("overrides", {"batch_size": 32})
    base = {"algorithm": "a2pr", "task": "hopper-random", "dataset": "tiny-hopper.hdf5", "steps": 10}
    spec = telemetry_pb2.TrainingSpec(**{**base, **fields})
    spec.overrides.update(overrides)
    return spec


def _post(url: str, method: str, body: bytes, content_type: str, token: str | None) -> tuple[str, str | bytes]:
    """A Connect unary call: ("ok", response bytes) or (code, message)."""
    headers = {"Content-Type": content_type, "Connect-Protocol-Version": "1"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    request = urllib.request.Request(f"{url}a2pr.v1.Learner/{method}", data=body, headers=headers, method="POST")
    try:
        with urllib.request.urlopen(request, timeout=60) as response:
            return "ok", response.read()
    except urllib.error.HTTPError as exc:
        error = json.loads(exc.read() or b"{}")
        return error.get("code", f"http {exc.code}"), error.get("message", "")


def _grpc(env: dict[str, Any], method: str, request: bytes, token: str | None) -> tuple[str, str]:
    """The same bytes through the gRPC port: ("ok", "") or (code, details)."""
    metadata = (("authorization", f"Bearer {token}"),) if token else ()
    call = env["bare"].unary_unary(f"/a2pr.v1.Learner/{method}")  # bytes in, bytes out
    try:
        call(request, metadata=metadata, timeout=60)
        return "ok", ""
    except grpc.RpcError as exc:
        return exc.code().name.lower(), exc.details()


# (method, request, token): requests every port must refuse.
BAD = [
    ("StartTraining", learner_pb2.StartTrainingRequest(spec=_spec(steps=0)), WRITE),
    ("StartTraining", learner_pb2.StartTrainingRequest(spec=_spec(algorithm="ppo")), WRITE),
    ("StartTraining", learner_pb2.StartTrainingRequest(spec=_spec(overrides={"w2": float("nan")})), WRITE),
    ("StartTraining", learner_pb2.StartTrainingRequest(spec=_spec(dataset="../etc/passwd")), WRITE),
    ("StartTraining", learner_pb2.StartTrainingRequest(spec=_spec(dataset="no-such-file.hdf5")), WRITE),
    ("StartTraining", learner_pb2.StartTrainingRequest(spec=_spec(task="walker2d-random")), WRITE),
    ("StartTraining", learner_pb2.StartTrainingRequest(), WRITE),
    ("StartTraining", learner_pb2.StartTrainingRequest(spec=_spec()), READ),
    ("StartTraining", learner_pb2.StartTrainingRequest(spec=_spec()), None),
    ("StartTraining", learner_pb2.StartTrainingRequest(spec=_spec()), "wrong-token-0123456789abcdef"),
    ("StopTraining", learner_pb2.StopTrainingRequest(run_id="no-such-run"), WRITE),
    ("GetRun", learner_pb2.GetRunRequest(run_id="ev\x00il"), READ),
    ("GetRun", learner_pb2.GetRunRequest(run_id="x" * 5000), READ),
    ("ListRuns", learner_pb2.ListRunsRequest(page_size=5000), READ),
    ("ListRuns", learner_pb2.ListRunsRequest(page_token="not-a-token"), READ),
    ("ListEvaluations", learner_pb2.ListEvaluationsRequest(run_id="no-such-run"), READ),
    ("ReportEvaluation", learner_pb2.ReportEvaluationRequest(run_id="no-such-run"), READ),
]


@pytest.mark.parametrize("method, request_, token", BAD, ids=[f"{m}-{i}" for i, (m, _, _) in enumerate(BAD)])
def test_the_same_bad_request_gets_the_same_code_and_message_on_both_ports(env, method, request_, token) -> None:
    raw = request_.SerializeToString()
    grpc_code, grpc_details = _grpc(env, method, raw, token)
    assert grpc_code != "ok", (method, request_)
    assert _post(env["url"], method, raw, "application/proto", token) == (grpc_code, grpc_details)


def test_json_and_undecodable_requests(env) -> None:
    url = env["url"]
    spec = {"spec": {"algorithm": "a2pr", "task": "hopper-random", "dataset": "tiny-hopper.hdf5", "steps": 0}}
    code, message = _post(url, "StartTraining", json.dumps(spec).encode(), "application/json", WRITE)
    assert (code, message) == _grpc(
        env, "StartTraining", learner_pb2.StartTrainingRequest(spec=_spec(steps=0)).SerializeToString(), WRITE
    )
    # Undecodable: INVALID_ARGUMENT on both (gRPC's own answer would be INTERNAL).
    assert _grpc(env, "GetRun", b"\xff\xff", READ)[0] == "invalid_argument"
    assert _post(url, "GetRun", b"\xff\xff", "application/proto", READ)[0] == "invalid_argument"
    code, message = _post(url, "StartTraining", b'{"spec": {"stpes": 10}}', "application/json", WRITE)
    assert code == "invalid_argument" and 'no field named "stpes"' in str(message), message
    assert _post(url, "GetRun", b"{not json", "application/json", READ)[0] == "invalid_argument"
    # ... but the token is checked first, as on the gRPC port: a stranger learns nothing of parsing.
    assert _grpc(env, "GetRun", b"\xff\xff", None)[0] == "unauthenticated"
    assert _post(url, "GetRun", b"{not json", "application/json", None)[0] == "unauthenticated"


def test_a_request_over_the_size_limit_is_refused_on_both_ports(env) -> None:
    big = learner_pb2.GetRunRequest(run_id="r" * (4 * 1024 * 1024 + 16)).SerializeToString()
    assert _grpc(env, "GetRun", big, READ)[0] == "resource_exhausted"
    assert _post(env["url"], "GetRun", big, "application/proto", READ)[0] == "resource_exhausted"


def _open_stream(url: str, method: str, request: dict[str, Any], token: str) -> http.client.HTTPResponse:
    body = json.dumps(request).encode()
    frame = struct.pack(">BI", 0, len(body)) + body
    headers = {"Content-Type": "application/connect+json", "Authorization": f"Bearer {token}"}
    req = urllib.request.Request(f"{url}a2pr.v1.Learner/{method}", data=frame, headers=headers, method="POST")
    return urllib.request.urlopen(req, timeout=60)


def _messages(response: http.client.HTTPResponse) -> Iterator[tuple[int, dict[str, Any]]]:
    """(flags, message) per envelope of a Connect stream; flag 2 is the end of the stream."""
    while True:
        head = response.read(5)
        if len(head) < 5:
            return
        flags, length = struct.unpack(">BI", head)
        yield flags, json.loads(response.read(length) or b"{}")
        if flags & 2:
            return


def _stream_error(url: str, token: str, run_id: str) -> dict[str, Any] | None:
    with _open_stream(url, "WatchRun", {"runId": run_id}, token) as response:
        for flags, message in _messages(response):
            if flags & 2:
                return message.get("error")
    return None


def test_streams_share_one_cap_across_ports_and_a_closed_browser_stream_frees_its_slot(env) -> None:
    url, stub = env["url"], env["write"]
    run = stub.StartTraining(learner_pb2.StartTrainingRequest(spec=_spec(steps=100_000, log_every=5)), timeout=60)
    try:
        assert _stream_error(url, READ, "no-such-run") == {
            "code": "not_found",
            "message": "run_id: no run 'no-such-run'",
        }
        # A browser's WatchRun: the snapshot, then live progress.
        browser = _open_stream(url, "WatchRun", {"runId": run.run_id}, READ)
        messages = _messages(browser)
        first = next(messages)[1]
        assert first["run"]["runId"] == run.run_id
        assert any("progress" in m for _, m in (next(messages) for _ in range(5)))
        # One gRPC stream and the browser's fill the cap: a third is refused on either port.
        grpc_watch = stub.WatchRun(learner_pb2.WatchRunRequest(run_id=run.run_id), timeout=120)
        next(grpc_watch)
        error = _stream_error(url, READ, run.run_id)
        assert error is not None and error["code"] == "resource_exhausted", error
        assert f"the learner's limit (max_streams) is {MAX_STREAMS}" in error["message"]
        with pytest.raises(grpc.RpcError) as info:
            next(stub.WatchRun(learner_pb2.WatchRunRequest(run_id=run.run_id), timeout=60))
        assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        # The browser goes away: its slot is free again within the stream's poll.
        browser.close()
        deadline = time.monotonic() + 30
        while True:
            try:
                again = stub.WatchRun(learner_pb2.WatchRunRequest(run_id=run.run_id), timeout=60)
                next(again)
                again.cancel()
                break
            except grpc.RpcError as exc:
                assert exc.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and time.monotonic() < deadline, exc
                time.sleep(0.5)
        grpc_watch.cancel()
    finally:
        stub.StopTraining(learner_pb2.StopTrainingRequest(run_id=run.run_id), timeout=60)


def test_cross_origin_calls_are_refused_and_the_page_is_same_origin_only(env) -> None:
    url = env["url"]
    request = urllib.request.Request(
        f"{url}a2pr.v1.Learner/ListRuns",
        data=b"{}",
        headers={
            "Content-Type": "application/json",
            "Origin": "http://evil.example",
            "Authorization": f"Bearer {READ}",
        },
        method="POST",
    )
    with pytest.raises(urllib.error.HTTPError) as info:
        urllib.request.urlopen(request, timeout=30)
    assert info.value.code == 403 and "Access-Control-Allow-Origin" not in info.value.headers
    preflight = urllib.request.Request(
        f"{url}a2pr.v1.Learner/ListRuns", headers={"Origin": "http://evil.example"}, method="OPTIONS"
    )
    with pytest.raises(urllib.error.HTTPError) as info:
        urllib.request.urlopen(preflight, timeout=30)
    assert info.value.code == 403
    # A GET comes from any page's <img>, without an Origin: no call is ever a GET.
    query = "encoding=json&message=%7B%7D"
    with pytest.raises(urllib.error.HTTPError) as info:
        urllib.request.urlopen(f"{url}a2pr.v1.Learner/ListRuns?{query}", timeout=30)
    assert info.value.code == 405
    # A page that rebinds its own name to 127.0.0.1 reaches nothing.
    rebound = urllib.request.Request(url, headers={"Host": "evil.example"})
    with pytest.raises(urllib.error.HTTPError) as info:
        urllib.request.urlopen(rebound, timeout=30)
    assert info.value.code == 421
    with urllib.request.urlopen(url, timeout=30) as page:
        assert "default-src 'self'" in page.headers["Content-Security-Policy"]


def test_downloads_need_a_token_and_name_only_the_runs_files(env, tmp_path: Path) -> None:
    url, stub = env["url"], env["write"]
    run = stub.StartTraining(learner_pb2.StartTrainingRequest(spec=_spec(steps=10, checkpoint_every=10)), timeout=60)
    events = list(env["read"].WatchRun(learner_pb2.WatchRunRequest(run_id=run.run_id), timeout=180))
    assert events[-1].run.state == learner_pb2.RUN_STATE_COMPLETED

    def get(path: str, token: str | None) -> tuple[int, bytes]:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        try:
            with urllib.request.urlopen(urllib.request.Request(url + path, headers=headers), timeout=60) as r:
                return r.status, r.read()
        except urllib.error.HTTPError as exc:
            return exc.code, exc.read()

    assert get(f"runs/{run.run_id}/export.csv", None)[0] == 401
    status, csv = get(f"runs/{run.run_id}/export.csv", READ)
    assert status == 200 and csv.startswith(b"topic,"), csv[:200]
    status, mcap = get(f"runs/{run.run_id}/mcap/0", READ)
    assert status == 200 and mcap.startswith(b"\x89MCAP"), mcap[:16]
    assert get(f"runs/{run.run_id}/mcap/7", READ)[0] == 404
    assert get("runs/no-such-run/export.csv", READ)[0] == 404
    assert get("runs/..%2F..%2Fregistry.sqlite/mcap/0", READ)[0] in (400, 404)


def test_a_configured_origin_gets_cors_headers_and_others_still_do_not(tmp_path: Path) -> None:
    from services.learner.server import serve

    dash = "http://dash.example:3000"
    server = serve(port=0, root_dir=tmp_path / "root", metrics_port=None, web_port=0, web_cors_origins=[dash])
    try:
        url = f"{server.web_url}a2pr.v1.Learner/ListRuns"
        preflight = urllib.request.Request(
            url, headers={"Origin": dash, "Access-Control-Request-Method": "POST"}, method="OPTIONS"
        )
        with urllib.request.urlopen(preflight, timeout=30) as response:
            assert response.status == 204
            assert response.headers["Access-Control-Allow-Origin"] == dash
            assert "authorization" in response.headers["Access-Control-Allow-Headers"]
        call = urllib.request.Request(
            url, data=b"{}", headers={"Content-Type": "application/json", "Origin": dash}, method="POST"
        )
        with urllib.request.urlopen(call, timeout=30) as response:
            assert response.headers["Access-Control-Allow-Origin"] == dash and json.loads(response.read()) == {}
        other = urllib.request.Request(
            url, data=b"{}", headers={"Content-Type": "application/json", "Origin": "http://other.example"}
        )
        with pytest.raises(urllib.error.HTTPError) as info:
            urllib.request.urlopen(other, timeout=30)
        assert info.value.code == 403
    finally:
        server.stop()
