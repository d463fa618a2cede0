"""The learner's web port: cheroot (CherryPy's HTTP/1.1 server: a bounded thread pool, keep-alive
connections waiting in a selector rather than in a thread, TLS) serving ``ConsoleApp``.

The same access rules as the gRPC port (``services.security``): 127.0.0.1 by default; a
non-loopback address needs TLS and a token, or ``insecure``; the gRPC port's certificate and
key (and client CA for mutual TLS) serve here too.
"""

from __future__ import annotations

import ssl
import threading
from typing import Any

from cheroot import wsgi
from cheroot.ssl.builtin import BuiltinSSLAdapter

from services.security.tls import is_loopback

#: Request line and headers at most this large (a bearer token is at most 4 KiB).
MAX_HEADER_BYTES = 16 * 1024


class _Gateway(wsgi.Gateway_10):
    """cheroot's WSGI gateway, plus the connection's socket (``a2pr.socket``): a stream polls it
    to learn that its browser went away."""

    def get_environ(self) -> dict[str, Any]:  # type: ignore[override]  # cheroot's stub says None; it returns the environ
        env: dict[str, Any] = super().get_environ()
        env["a2pr.socket"] = self.req.conn.socket
        return env


class WebServer:
    """``app`` on ``host:port`` (0: a free port) in a thread of its own; ``stop()`` ends it."""

    def __init__(
        self,
        app: Any,
        host: str,
        port: int,
        threads: int,
        max_body_bytes: int,
        tls: tuple[str, str, str | None] | None = None,
    ) -> None:
        self._server = wsgi.Server((host, port), app, numthreads=threads, max=threads, timeout=30, shutdown_timeout=5)
        self._server.gateway = _Gateway
        self._server.max_request_header_size = MAX_HEADER_BYTES
        self._server.max_request_body_size = max_body_bytes + 64 * 1024  # an envelope's header, compression
        self.scheme = "http"
        if tls is not None:
            cert, key, client_ca = tls
            adapter = BuiltinSSLAdapter(cert, key)
            if client_ca:
                adapter.context.load_verify_locations(cafile=client_ca)
                adapter.context.verify_mode = ssl.CERT_REQUIRED
            self._server.ssl_adapter = adapter
            self.scheme = "https"
        self._server.prepare()  # binds: an OSError here is the caller's (port in use)
        self.host = host
        self.port = int(self._server.bind_addr[1])
        self._thread = threading.Thread(target=self._server.serve, name="a2pr-web", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        shown = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        shown = f"[{shown}]" if ":" in shown else shown
        return f"{self.scheme}://{shown}:{self.port}/"

    @property
    def loopback(self) -> bool:
        return is_loopback(self.host)

    def stop(self) -> None:
        self._server.stop()
        self._thread.join(timeout=10)
