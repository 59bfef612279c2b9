"""The HTTP listening sockets, which refuse overload at the accept itself.

`bind_listeners` binds what uvicorn would bind for (host, port) (a socket per address, as
asyncio's `create_server` does), as `RefusingListener`s, and the server is handed those.
A `RefusingListener` looks at each connection it accepts before the event loop makes
anything of it (`MSG_PEEK`): a plain `POST /v1/score` whose head and whole declared body are
already in is answered 429 there when every HTTP scoring slot is taken (`HttpAdmission`),
and closed, with no transport, protocol, task or parsing; its bytes are discarded unparsed.
A few system calls, in the loop's accept callback: a burst of hundreds of refused clients is
answered in a few ms, where each used to cost a connection's whole setup and teardown. One
within the bound takes its slot there, so that the next one counts it.

Every other connection (TLS, any other request, a head or body not all in yet, a keep-alive
request) goes on to the connection guard as before, which refuses at the head
(`guard.guarded_protocol`), so the bound is the same on both paths; this one is cheaper. On
Linux the kernel hands a connection over once its first bytes are in (`TCP_DEFER_ACCEPT`),
so a small request is usually whole at its accept.

(A thread of its own accepting instead was measured, in `tadpole bench hostile`: its p99 was
worse, as each of its system calls hands the GIL to the busy event loop and waits to get it
back, while the loop answers a burst with the GIL it holds.)
"""

from __future__ import annotations

import socket
import weakref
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
"""Refusals answered within one accept call; then the loop gets a turn (the rest wait for
its next one)."""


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
            except Exception as e:  # never lose the connection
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
