"""The learner's web port as one WSGI application: the Learner API over Connect
(``/a2pr.v1.Learner/<Method>``), the console's page and files, the run schema, and a run's MCAP
files and CSV export.

Rules of the port, before anything is served:

- **Host**: on a loopback bind, a request whose ``Host`` is not a loopback name is refused
  (a web page that rebinds its own name to 127.0.0.1 reaches nothing).
- **POST only** for API calls: a GET can come from any page (an ``<img>``), with no ``Origin``.
- **Origin**: a request that carries an ``Origin`` other than the page's own is refused with 403
  unless that origin is configured (``cors_origins``); only configured origins get CORS headers,
  so by default no other site's script can call the API or read an answer.
- **Downloads** are a ``GetRun`` through the API first, with the request's bearer token: the
  same token check as every read call, and only the files that the run's record names.
"""

from __future__ import annotations

import io
import json
import mimetypes
import re
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from connectrpc.errors import ConnectError

from a2pr.v1 import learner_pb2
from services.learner import connect
from services.security.tls import is_loopback

STATIC_DIR = Path(__file__).resolve().parent / "static"
API_PREFIX = f"/{connect.SERVICE}/"

StartResponse = Callable[..., Any]

#: A page served here may load only this origin's scripts and styles and call only this origin.
CONTENT_SECURITY_POLICY = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self'; "
    "frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
)
_SECURITY_HEADERS = [
    ("Content-Security-Policy", CONTENT_SECURITY_POLICY),
    ("X-Content-Type-Options", "nosniff"),
    ("Referrer-Policy", "no-referrer"),
]
_CORS_REQUEST_HEADERS = (
    "authorization, content-type, connect-protocol-version, connect-timeout-ms, x-grpc-web, x-user-agent, grpc-timeout"
)
_CORS_EXPOSE_HEADERS = "grpc-status, grpc-message, grpc-status-details-bin"
# /runs/<run_id>/mcap/<index> and /runs/<run_id>/export.csv
_DOWNLOAD = re.compile(r"^/runs/(?P<run>[^/]+)/(?:mcap/(?P<index>\d{1,4})|(?P<csv>export\.csv))$")
_HTTP_CODES = {
    "invalid_argument": "400 Bad Request",
    "unauthenticated": "401 Unauthorized",
    "permission_denied": "403 Forbidden",
    "not_found": "404 Not Found",
    "resource_exhausted": "429 Too Many Requests",
    "unavailable": "503 Service Unavailable",
}


def _text(start_response: StartResponse, status: str, body: str, extra: Sequence[tuple[str, str]] = ()) -> list[bytes]:
    data = body.encode()
    start_response(
        status,
        [("Content-Type", "text/plain; charset=utf-8"), ("Content-Length", str(len(data))), *_SECURITY_HEADERS, *extra],
    )
    return [data]


class _Tracked:
    """A response body that tells the API which connection it is served on while it is iterated."""

    def __init__(self, body: Iterable[bytes], sock: Any) -> None:
        self._body, self._sock = body, sock

    def __iter__(self) -> Iterator[bytes]:
        connect.set_connection(self._sock)
        try:
            yield from self._body
        finally:
            connect.set_connection(None)

    def close(self) -> None:
        close = getattr(self._body, "close", None)
        if close is not None:
            close()
        connect.set_connection(None)


class ConsoleApp:
    """WSGI: the Connect API, the console, the schema and a run's files on one port."""

    def __init__(
        self,
        api: Callable[[dict[str, Any], StartResponse], Iterable[bytes]],
        bridge: connect.GrpcBridge,
        root_dir: Path,
        run_dir: Callable[[str], Path],
        schema: dict[str, Any],
        loopback_only: bool,
        cors_origins: Sequence[str] = (),
    ) -> None:
        self.api = api
        self.bridge = bridge
        self.root_dir = root_dir
        self.run_dir = run_dir
        self._schema = json.dumps(schema).encode()
        self.loopback_only = loopback_only
        self.cors_origins = frozenset(o.rstrip("/") for o in cors_origins)

    def __call__(self, environ: dict[str, Any], start_response: StartResponse) -> Iterable[bytes]:
        host = environ.get("HTTP_HOST", "")
        if self.loopback_only and not is_loopback(urlsplit(f"//{host}").hostname or ""):
            return _text(
                start_response, "421 Misdirected Request", f"Host {host[:64]!r}: this port serves loopback names"
            )
        origin = environ.get("HTTP_ORIGIN")
        cors: list[tuple[str, str]] = []
        if origin is not None and origin != f"{environ.get('wsgi.url_scheme', 'http')}://{host}":
            if origin.rstrip("/") not in self.cors_origins:
                return _text(
                    start_response, "403 Forbidden", f"origin {origin[:64]!r} is not allowed (--web-cors-origin)"
                )
            cors = [
                ("Access-Control-Allow-Origin", origin),
                ("Vary", "Origin"),
                ("Access-Control-Expose-Headers", _CORS_EXPOSE_HEADERS),
            ]
        method, path = environ.get("REQUEST_METHOD", "GET"), environ.get("PATH_INFO", "/")
        if method == "OPTIONS":
            if not cors:
                return _text(start_response, "403 Forbidden", "no cross-origin access is configured")
            allow = [
                ("Access-Control-Allow-Methods", "POST, GET"),
                ("Access-Control-Allow-Headers", _CORS_REQUEST_HEADERS),
                ("Access-Control-Max-Age", "600"),
            ]
            start_response("204 No Content", [*cors, *allow])
            return []
        if path.startswith(API_PREFIX):
            if method != "POST":  # a GET could come from any page's <img>, with no Origin: never a call
                return _text(start_response, "405 Method Not Allowed", "API calls are POSTs", [("Allow", "POST")])

            def respond(status: str, headers: list[tuple[str, str]], exc_info: Any = None) -> Any:
                return start_response(status, [*headers, *cors], exc_info)

            return _Tracked(self.api(environ, respond), environ.get("a2pr.socket"))
        if method != "GET":
            return _text(start_response, "405 Method Not Allowed", f"{method} {path[:64]}", [("Allow", "GET")])
        if path in ("/", "/index.html"):
            return self._static(start_response, "index.html")
        if path.startswith("/static/"):
            return self._static(start_response, path.removeprefix("/static/"))
        if path == "/schema.json":
            return self._bytes(start_response, self._schema, "application/json", cors)
        match = _DOWNLOAD.match(path)
        if match:
            return self._download(environ, start_response, match, cors)
        return _text(start_response, "404 Not Found", f"no page {path[:64]!r}")

    def _bytes(
        self, start_response: StartResponse, data: bytes, content_type: str, extra: Sequence[tuple[str, str]] = ()
    ) -> list[bytes]:
        start_response(
            "200 OK", [("Content-Type", content_type), ("Content-Length", str(len(data))), *_SECURITY_HEADERS, *extra]
        )
        return [data]

    def _static(self, start_response: StartResponse, name: str) -> list[bytes]:
        path = (STATIC_DIR / name).resolve()
        if not path.is_relative_to(STATIC_DIR) or not path.is_file():
            return _text(start_response, "404 Not Found", f"no file {name[:64]!r}")
        content_type = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
        if content_type.startswith("text/") or content_type.endswith("javascript"):
            content_type += "; charset=utf-8"
        return self._bytes(start_response, path.read_bytes(), content_type, [("Cache-Control", "no-cache")])

    def _download(
        self, environ: dict[str, Any], start_response: StartResponse, match: re.Match[str], cors: list[tuple[str, str]]
    ) -> Iterable[bytes]:
        run_id = match["run"]
        auth = environ.get("HTTP_AUTHORIZATION")
        metadata = (("authorization", auth),) if auth else ()
        context = connect.CallContext(metadata, f"connect:{environ.get('REMOTE_ADDR', 'unknown')}", lambda: True)
        request = connect.Undecoded(learner_pb2.GetRunRequest(run_id=run_id).SerializeToString(), "proto")
        try:
            run = self.bridge.unary("GetRun", request, learner_pb2.GetRunRequest, context)
        except ConnectError as exc:
            status = _HTTP_CODES.get(exc.code.value, "500 Internal Server Error")
            return _text(start_response, status, f"{exc.code.value}: {exc.message}", cors)
        if match["csv"]:
            from services.telemetry.export import export_csv

            out = io.StringIO()
            export_csv(self.run_dir(run.run_id), out)
            disposition = [("Content-Disposition", f'attachment; filename="{run.run_id}.csv"'), *cors]
            return self._bytes(start_response, out.getvalue().encode(), "text/csv; charset=utf-8", disposition)
        index = int(match["index"])
        if index >= len(run.mcap_files):
            return _text(
                start_response, "404 Not Found", f"run {run.run_id} has {len(run.mcap_files)} MCAP file(s)", cors
            )
        path = self.root_dir / run.mcap_files[index]
        disposition = [("Content-Disposition", f'attachment; filename="{run.run_id}-{path.name}"'), *cors]
        return self._file(start_response, path, disposition)

    def _file(self, start_response: StartResponse, path: Path, extra: Sequence[tuple[str, str]]) -> Iterator[bytes]:
        size = path.stat().st_size  # a live segment grows: send what is there now
        start_response(
            "200 OK",
            [("Content-Type", "application/octet-stream"), ("Content-Length", str(size)), *_SECURITY_HEADERS, *extra],
        )

        def chunks() -> Iterator[bytes]:
            left = size
            with path.open("rb") as f:
                while left > 0:
                    data = f.read(min(left, 1 << 20))
                    if not data:
                        return
                    left -= len(data)
                    yield data

        return chunks()
