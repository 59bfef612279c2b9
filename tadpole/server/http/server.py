"""`HttpServer`: uvicorn in a background thread, behind the connection guard."""

from __future__ import annotations

import asyncio
import logging
import socket
import threading
import time
from typing import Any

import uvicorn
from fastapi import FastAPI

from tadpole.common.auth import read_tls_files
from tadpole.server.http.guard import MAX_HEAD_BYTES, RateLimitedLog, guarded_protocol
from tadpole.server.http.listener import bind_listeners

log = logging.getLogger("tadpole.server.http")


def _quiet_loop_errors(loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
    """The event loop's error handler: accept failures (EMFILE...) as rate-limited lines."""
    message = str(context.get("message", "event loop error"))
    error = context.get("exception")
    if "accept" in message or isinstance(error, OSError):
        _LOOP_LOG("HTTP: %s: %s", message, error)
        return
    loop.default_exception_handler(context)


_LOOP_LOG = RateLimitedLog()


class HttpServer:
    """uvicorn in a background thread; `start()` returns the bound port (port 0 picks one).

    With `tls_cert` and `tls_key` (PEM files) it serves HTTPS. Connections are bounded in
    number and in the time a request head and body may take (`guarded_protocol`), overload
    is refused at the accept where it can be (`listener`), and accept errors (out of file
    descriptors) are logged as rate-limited lines, not tracebacks.
    """

    def __init__(
        self,
        app: FastAPI,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        grace_s: int = 2,
        tls_cert: str | None = None,
        tls_key: str | None = None,
        header_timeout_s: float = 10.0,
        body_timeout_s: float = 30.0,
        max_connections: int = 512,
    ):
        self.host = host
        self.scheme = "http" if read_tls_files(tls_cert, tls_key) is None else "https"
        self._admission = getattr(app.state, "admission", None)
        self._backlog = min(2048, max_connections)
        self._listeners: list[socket.socket] = []
        config = uvicorn.Config(
            app,
            host=host,
            port=port,
            log_level="warning",
            timeout_graceful_shutdown=grace_s,
            ssl_certfile=tls_cert,
            ssl_keyfile=tls_key,
            http=guarded_protocol(
                header_timeout_s,
                body_timeout_s,
                max_connections,
                self._admission,
            ),
            backlog=self._backlog,
            h11_max_incomplete_event_size=MAX_HEAD_BYTES,  # the guard's head bound, made once
        )
        self.server = uvicorn.Server(config)
        self._thread: threading.Thread | None = None
        self.port = 0

    def start(self, timeout: float = 10.0) -> int:
        """Listen; returns the bound port, or raises OSError if it cannot."""
        refusing = self._admission if self.scheme == "http" else None  # TLS: cannot peek
        self._listeners = bind_listeners(
            self.host, self.server.config.port, self._backlog, refusing
        )
        self._thread = threading.Thread(target=self._run, name="tadpole-http", daemon=True)
        self._thread.start()
        until = time.monotonic() + timeout
        while not self.server.started:
            if not self._thread.is_alive():
                raise OSError(f"could not listen on {self.host}:{self.server.config.port}")
            if time.monotonic() > until:
                self.stop()
                raise TimeoutError(f"HTTP server not started within {timeout} s")
            time.sleep(0.01)
        self.port = int(self.server.servers[0].sockets[0].getsockname()[1])
        return self.port

    def _run(self) -> None:
        try:
            with asyncio.Runner() as runner:
                runner.get_loop().set_exception_handler(_quiet_loop_errors)
                runner.run(self.server.serve(sockets=self._listeners))
        except SystemExit:  # uvicorn exits when its startup fails; start() reports it
            pass
        finally:
            for sock in self._listeners:
                sock.close()

    def stop(self, timeout: float = 5.0) -> bool:
        """Stop accepting, let in-flight requests finish (grace_s), then stop the thread.

        Waits `timeout` for that, then forces the connections closed and waits one second
        more; returns whether the server thread ended."""
        if self._thread is None:
            return True
        self.server.should_exit = True
        self._thread.join(timeout)
        if self._thread.is_alive():
            self.server.force_exit = True
            self._thread.join(1.0)
        ended = not self._thread.is_alive()
        self._thread = None
        return ended

    def __enter__(self) -> HttpServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
