"""The web port under the gRPC port's access rules, set up as ``a2pr learner serve`` sets it up:
TLS with the same certificate (and mutual TLS with the same client CA), the same read and
write tokens."""

from __future__ import annotations

import json
import ssl
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.cli.main import build_parser
from tests.security.conftest import READ_TOKEN


def _serve(tmp_path: Path, data_dir: Path, pki, token_files, *extra: str) -> object:
    from services.cli.learner import start_server

    read, write = token_files
    args = build_parser().parse_args([
        "learner", "serve", "--port", "0", "--metrics-port", "-1", "--root", str(tmp_path / "root"),
        "--data-dir", str(data_dir), "--run-threads", "--no-resume",
        "--tls-cert", str(pki.server_cert), "--tls-key", str(pki.server_key),
        "--token-file", str(read), "--write-token-file", str(write), *extra,
    ])  # fmt: skip
    return start_server(args)


@pytest.fixture
def tls_web(tmp_path: Path, data_dir: Path, pki, token_files) -> Iterator[object]:
    server = _serve(tmp_path, data_dir, pki, token_files)
    try:
        yield server
    finally:
        server.stop()


def _list_runs(url: str, context: ssl.SSLContext | None, token: str | None) -> tuple[int, dict]:
    headers = {"Content-Type": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    request = urllib.request.Request(f"{url}a2pr.v1.Learner/ListRuns", data=b"{}", headers=headers, method="POST")
    try:
        with urllib.request.urlopen(request, timeout=30, context=context) as response:
            return response.status, json.loads(response.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def test_the_web_port_speaks_tls_with_the_grpc_ports_certificate_and_tokens(tls_web, pki) -> None:
    url = tls_web.web_url
    assert url.startswith("https://127.0.0.1:")
    trusted = ssl.create_default_context(cafile=str(pki.ca))
    assert _list_runs(url, trusted, READ_TOKEN) == (200, {})
    status, error = _list_runs(url, trusted, None)
    assert (status, error["code"]) == (401, "unauthenticated")
    with pytest.raises(urllib.error.URLError):  # an untrusted CA
        _list_runs(url, ssl.create_default_context(cafile=str(pki.other_ca)), READ_TOKEN)
    with pytest.raises((urllib.error.URLError, ConnectionError)):  # plaintext to the TLS port
        _list_runs(url.replace("https://", "http://"), None, READ_TOKEN)


def test_mutual_tls_on_the_web_port_refuses_a_client_without_a_certificate(
    tmp_path: Path, data_dir: Path, pki, token_files
) -> None:
    server = _serve(tmp_path, data_dir, pki, token_files, "--tls-client-ca", str(pki.ca))
    try:
        url = server.web_url
        bare = ssl.create_default_context(cafile=str(pki.ca))
        with pytest.raises((urllib.error.URLError, ConnectionError, ssl.SSLError)):
            _list_runs(url, bare, READ_TOKEN)
        with_cert = ssl.create_default_context(cafile=str(pki.ca))
        with_cert.load_cert_chain(str(pki.client_cert), str(pki.client_key))
        assert _list_runs(url, with_cert, READ_TOKEN) == (200, {})
    finally:
        server.stop()
