"""The HTTP listening sockets and their accept thread, which refuse overload themselves.

`bind_listeners` binds what uvicorn would bind for (host, port) (a socket per address, as
asyncio's `create_server` does), as `RefusingListener`s, and an `Acceptor` thread, not the
event loop, accepts their connections. While every HTTP scoring slot is taken
(`HttpAdmission`), a `RefusingListener` looks at each connection it accepts (`MSG_PEEK`):
a plain `POST /v1/score` whose head and whole declared body are already in is answered 429
right there and closed, with no transport, protocol, task or parsing; its bytes are
discarded unparsed. A few system calls in a thread of its own: a refusal waits neither for
the event loop's turn (the loop may be busy for tens of ms with the admitted requests) nor
behind a burst of others, only for the GIL (at most the interpreter's switch interval).
Within the bound, such a request takes its slot at the accept, so that the next one counts it.

Every other connection (TLS, any other request, a head or body not all in yet) is handed to
the event loop, and the connection guard (`guard.guarded_protocol`) goes on as before: it
refuses at the head what the listener could not see whole, so the bound is the same on both
paths. On Linux the kernel hands a connection over once its first bytes are in
(`TCP_DEFER_ACCEPT`), so a small request is usually whole at its accept.
"""

from __future__ import annotations

import errno
import selectors
import socket
import threading
import weakref
from collections.abc import Callable
from typing import Any

from tadpole.server.http.guard import (
    MAX_HEAD_BYTES,
    HttpAdmission,
    RateLimitedLog,
    refusable_head,
)

PEEK_BYTES = MAX_HEAD_BYTES + 64 * 1024
"""The most a listener looks at: a head and a small body. A request not all in by then
goes on to the connection guard."""
DEFER_ACCEPT_S = 1
"""The kernel hands a connection to the server once its first bytes are in, or after about
this long (Linux's TCP_DEFER_ACCEPT): so a request usually arrives whole with its accept."""
REFUSALS_PER_ACCEPT = 512
"""Refusals answered within one accept call (then the thread looks at its other sockets)."""
RESOURCE_ERRORS = (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM)
PAUSE_S = 1.0
"""How long the accept thread pauses after an accept failed for lack of resources (as
asyncio's own accept does)."""


_LOG = RateLimitedLog()


class RefusingListener(socket.socket):
    """A listening socket whose `accept` answers refusable requests itself (module docstring).

    `admission` is None for TLS (the listener cannot read the request): then it is a plain
    listening socket."""

    admission: HttpAdmission | None = None

    def accept(self) -> tuple[socket.socket, Any]:
        admission = self.admission
        refused = 0
        while True:
            conn, addr = super().accept()  # BlockingIOError when none is pending
            try:
                if admission is None or not _refused(conn, admission):
                    return conn, addr
            except Exception as e:  # never lose the connection (nor the accept thread)
                _LOG("HTTP: could not screen an accepted connection: %r", e)
                if conn.fileno() >= 0:
                    return conn, addr
            refused += 1
            if refused >= REFUSALS_PER_ACCEPT:
                raise BlockingIOError("refused enough for one accept call")


def _refused(conn: socket.socket, admission: HttpAdmission) -> bool:
    """Answer `conn` 429 and close it when it holds a whole score request past the bound; a
    whole one within it takes its slot (for its protocol to claim). False: handed on."""
    try:
        data = conn.recv(PEEK_BYTES, socket.MSG_PEEK | socket.MSG_DONTWAIT)
    except OSError:  # nothing arrived yet (or it is gone): the guard's turn
        return False
    size = refusable_head(data)
    if size is None or size != len(data) or size >= PEEK_BYTES:
        return False  # not a score request, or not all in: the guard's turn
    fd = conn.fileno()
    answer = admission.admit(fd)
    if not isinstance(answer, bytes):  # admitted: its slot goes with it
        weakref.finalize(conn, admission.drop, fd, answer)  # freed if never claimed
        return False
    try:
        conn.recv(size, socket.MSG_DONTWAIT)  # all it sent: the close is a FIN, not a reset
        conn.send(answer, socket.MSG_DONTWAIT)
    except OSError:
        pass  # the client is gone; it was refused all the same
    finally:
        conn.close()
    return True


def bind_listeners(
    host: str, port: int, backlog: int, admission: HttpAdmission | None
) -> list[socket.socket]:
    """Listening sockets for (host, port), one per address of `host` (as asyncio binds them),
    refusing at the accept through `admission` (None: never); OSError if one cannot bind."""
    infos = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    listeners: list[socket.socket] = []
    seen: set[tuple[Any, ...]] = set()
    try:
        for family, kind, proto, _, address in infos:
            if (family, address) in seen:
                continue
            seen.add((family, address))
            sock = RefusingListener(family, kind, proto)
            listeners.append(sock)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if family == socket.AF_INET6 and hasattr(socket, "IPPROTO_IPV6"):
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
            try:
                sock.bind(address)
            except OSError as e:
                raise OSError(e.errno, f"could not listen on {host}:{port}: {e.strerror}") from None
            if hasattr(socket, "TCP_DEFER_ACCEPT"):  # Linux: woken once a request arrives
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_DEFER_ACCEPT, DEFER_ACCEPT_S)
            sock.listen(backlog)
            sock.setblocking(False)
            sock.admission = admission
    except OSError:
        for bound in listeners:
            bound.close()
        raise
    return listeners


class Acceptor:
    """A thread that accepts every connection of `listeners`: the listeners answer refusals
    themselves (`RefusingListener`), every other connection is passed, in the batches one
    wakeup accepted, to `hand_on` on `loop` (its event loop). Accept failures for lack of
    resources (EMFILE...) go to `on_error` and pause accepting for `PAUSE_S`."""

    def __init__(
        self,
        listeners: list[socket.socket],
        loop: Any,
        hand_on: Callable[[list[socket.socket]], None],
        on_error: Callable[[OSError], None],
        backlog: int = 512,
    ):
        self.listeners = listeners
        self.loop = loop
        self.hand_on = hand_on
        self.on_error = on_error
        self.backlog = backlog
        self._stop = threading.Event()
        self._wake_r, self._wake_w = socket.socketpair()
        self._thread = threading.Thread(target=self._run, name="tadpole-http-accept", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop accepting (the listeners stay open: their owner closes them)."""
        self._stop.set()
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout)
        self._wake_r.close()
        self._wake_w.close()

    def _run(self) -> None:
        with selectors.DefaultSelector() as selector:
            for listener in self.listeners:
                selector.register(listener, selectors.EVENT_READ)
            selector.register(self._wake_r, selectors.EVENT_READ)
            while not self._stop.is_set():
                batch: list[socket.socket] = []
                failed: OSError | None = None
                try:
                    for key, _ in selector.select():
                        if key.fileobj is not self._wake_r:
                            failed = self._accept(key.fileobj, batch) or failed  # type: ignore[arg-type]
                except Exception as e:  # never end while the server runs: say so, go on
                    if self._stop.is_set():
                        break
                    _LOG("HTTP: the accept thread met %r; accepting on", e)
                    self._stop.wait(0.01)
                if batch and not self._give(batch):
                    return
                if failed is not None:
                    self.on_error(failed)
                    self._stop.wait(PAUSE_S)

    def _accept(self, listener: socket.socket, batch: list[socket.socket]) -> OSError | None:
        """Accept what is pending on `listener` into `batch`; the resource error, if one."""
        for _ in range(self.backlog):
            try:
                conn, _ = listener.accept()
            except (BlockingIOError, InterruptedError, ConnectionAbortedError):
                return None
            except OSError as e:
                if e.errno in RESOURCE_ERRORS:
                    return e
                if not self._stop.is_set():  # else closed under us while stopping
                    self.on_error(e)
                return None
            batch.append(conn)
        return None

    def _give(self, batch: list[socket.socket]) -> bool:
        """Pass `batch` to the loop; False (and closed) when the loop is gone."""
        try:
            self.loop.call_soon_threadsafe(self.hand_on, batch)
            return True
        except RuntimeError:  # the event loop is closed: the server has stopped
            for conn in batch:
                conn.close()
            return False
