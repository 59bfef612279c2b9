"""The HTTP connection guard: every bound a server facing hostile clients needs, in one place.

Kept apart, so that no kind of client shuts out another:

- **Connections** (`guarded_protocol`): a request head must be in within the header timeout,
  a body within the body timeout (+ 5 s), and a head is at most `MAX_HEAD_BYTES` (431).
  At `max_connections`, a new connection evicts the one that has waited longest for a request
  head (a slowloris socket, or an idle keep-alive one) instead of being refused, so sockets
  that never send a request cannot deny the clients that do. A connection not yet heard from
  is spared for `SPARED_S` (the event loop may not have read its head yet).
- **Request bytes** (`BodyBudget`, `read_body`): a body holds bytes of the shared budget
  (`Admission`, both protocols) only as they arrive, never as declared, and at most the
  message limit per connection (413 past it). A client that declares 64 MiB and trickles a
  byte holds one byte, until the body timeout answers 408.
- **Scoring in progress** (`HttpAdmission`): the HTTP requests that hold a body and wait for
  the batcher are bounded (`--http-max-inflight`); past it a request is refused 429 at once:
  by the listening socket when it came whole with its connection (`listener`: no transport,
  protocol, task or parsing), else by the connection itself as soon as the head is in
  (`HttpAdmission.early_refusal`: no parsing, no routing, no task). A slot is taken only
  once the body is in (at the accept, or at the head, for a request that came whole), so
  slow bodies do not hold it.

Refusals of the core's kind (429, 499, 503, 504) come from `tadpole.common.status.status_for`;
log lines about refusals are rate limited (`RateLimitedLog`), never tracebacks.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import Callable
from concurrent import futures
from typing import Any

from starlette.requests import Request

from tadpole.common.batcher import DeadlineExpired
from tadpole.common.status import Overloaded
from tadpole.common.transport import Admission, Slots
from tadpole.server.http.codec import Reject, rejected

log = logging.getLogger("tadpole.server.http")

MAX_HEAD_BYTES = 16 * 1024
"""Largest request head (request line and headers) accepted; larger ones get 431."""
SPARED_S = 5.0
"""A new connection that has sent nothing yet is not evicted for this long."""


class RateLimitedLog:
    """Logs one line per `every_s` at most, counting what it held back (no tracebacks)."""

    def __init__(self, every_s: float = 10.0):
        self.every_s = every_s
        self._last = -float("inf")
        self._held = 0

    def __call__(self, message: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._last < self.every_s:
            self._held += 1
            return
        held, self._held, self._last = self._held, 0, now
        suffix = f" ({held} more like it not logged)" if held else ""
        log.warning(message + suffix, *args)


# --- the collector -------------------------------------------------------------------------


# --- scoring in progress -------------------------------------------------------------------


class Ticket:
    """One HTTP scoring slot; `release` frees it once, whoever calls it first (the route when
    it answers, or the connection when its response is complete or it is lost)."""

    __slots__ = ("_slots",)

    def __init__(self, slots: Slots):
        self._slots: Slots | None = slots

    def release(self) -> None:
        slots, self._slots = self._slots, None
        if slots is not None:
            slots.release()


class HttpAdmission:
    """HTTP scoring requests in progress (body in, waiting for the batcher), bounded (`Slots`).

    `limit()` is read once, at the first request (the loaded core's `http_max_inflight`).
    """

    def __init__(self, limit: Callable[[], int], on_refused: Callable[[int], None]):
        self._limit = limit
        self.on_refused = on_refused  # counts an early refusal (the metrics)
        self._slots: Slots | None = None
        self._refusal: tuple[str, bytes] | None = None  # (detail, the whole 429 response)
        self._handed: dict[int, Ticket] = {}  # slots taken at the accept, by connection fd

    @property
    def slots(self) -> Slots:
        if self._slots is None:
            self._slots = Slots("HTTP scoring requests", self._limit())
        return self._slots

    def full(self) -> bool:
        return self.slots.in_use >= self.slots.limit

    def take(self) -> None:
        """Take a slot, or raise `Reject` (429, Retry-After) when all are taken."""
        refused = self.slots.try_take()
        if refused is not None:
            raise rejected(Overloaded(refused))

    def refuse(self) -> Reject:
        """The answer to a request that finds every slot taken (counted as refused)."""
        slots = self.slots
        slots.refused += 1
        return rejected(
            Overloaded(f"{slots.in_use} {slots.what} are in progress; the limit is {slots.limit}")
        )

    def release(self) -> None:
        self.slots.release()

    def ticket(self) -> Ticket:
        """Take a slot as a `Ticket` (released once), or raise `Reject` when all are taken."""
        self.take()
        return Ticket(self.slots)

    def admit(self, fd: int) -> Ticket | bytes:
        """At the accept of a connection (file descriptor `fd`) that holds a whole score
        request: its slot, kept for its protocol to claim (`claim`), or, when every slot is
        taken, the whole 429 response (counted as refused)."""
        refused = self.slots.try_take()  # the one check, under the slots' lock
        if refused is None:
            ticket = Ticket(self.slots)
            self._handed[fd] = ticket
            return ticket
        return self._refusal_bytes(rejected(Overloaded(refused)))

    def claim(self, fd: int) -> Ticket | None:
        """The slot taken at the accept of the connection of `fd`, if any (once)."""
        return self._handed.pop(fd, None) if self._handed else None

    def drop(self, fd: int, ticket: Ticket) -> None:
        """The connection of `fd` is gone: free the slot taken at its accept, unclaimed or
        not (`Ticket.release` frees it once)."""
        if self._handed.get(fd) is ticket:
            del self._handed[fd]
        ticket.release()

    def early_refusal(self) -> bytes | None:
        """For a score request whose head just arrived: the whole 429 response when every slot
        is taken (sent before the body is read, without routing), else None."""
        if not self.full():
            return None
        return self._refusal_bytes(self.refuse())

    def _refusal_bytes(self, reject: Reject) -> bytes:
        """`reject` counted (`on_refused`) and as a whole response (the same bytes while the
        same number is in progress)."""
        self.on_refused(reject.status)
        cached = self._refusal
        if cached is None or cached[0] != reject.detail:
            cached = self._refusal = (reject.detail, raw_response(reject))
        return cached[1]


def raw_response(reject: Reject) -> bytes:
    """A refusal as the bytes of a whole HTTP/1.1 response that closes the connection."""
    body = json.dumps({"detail": reject.detail}).encode()
    reason = _REASONS.get(reject.status, "Refused")
    head = [f"HTTP/1.1 {reject.status} {reason}", "content-type: application/json"]
    head += [f"{k.lower()}: {v}" for k, v in (reject.headers or {}).items()]
    head += [f"content-length: {len(body)}", "connection: close", "", ""]
    return "\r\n".join(head).encode() + body


_REASONS = {429: "Too Many Requests", 431: "Request Header Fields Too Large"}


# --- request bytes -------------------------------------------------------------------------


class BodyBudget:
    """The request bytes one body holds in the server's `Admission` budget, taken as they
    arrive (never as declared) and released once."""

    def __init__(self, admission: Admission):
        self.admission = admission
        self.held = 0

    def take(self, n: int) -> None:
        refused = self.admission.try_bytes(n)
        if refused is not None:
            raise rejected(Overloaded(refused))
        self.held += n

    def release(self) -> None:
        self.admission.release_bytes(self.held)
        self.held = 0


async def read_body(request: Request, limit: int, budget: BodyBudget, timeout_s: float) -> bytes:
    """The whole body, or `Reject`: 413 as soon as it is known to exceed `limit` bytes (the cap
    per connection), 429 when the server holds too many request bytes already, 408 if not in
    within `timeout_s`. Bytes are counted into `budget` chunk by chunk, as they arrive."""
    header = request.headers.get("content-length")
    declared = int(header) if header is not None and header.isdigit() else None
    if declared is not None and declared > limit:
        raise Reject(413, f"body of {declared} bytes exceeds the {limit}-byte limit")

    async def read() -> bytes:
        chunks, size = [], 0
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit:
                raise Reject(413, f"body exceeds the {limit}-byte limit")
            budget.take(len(chunk))
            chunks.append(chunk)
        return b"".join(chunks)

    try:
        return await asyncio.wait_for(read(), timeout_s)
    except TimeoutError:
        raise Reject(408, f"the body was not received within {timeout_s:g} s") from None


# --- connections ---------------------------------------------------------------------------


_SCORE_HEADS = (b"POST /v1/score ", b"POST /v1/score?")


def _content_length(head: bytes) -> int:
    """A head's Content-Length, or -1 when it has none (or not one plain number)."""
    for line in head.split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            value = value.strip()
            return int(value) if value.isdigit() else -1
    return -1


def refusable_head(data: bytes) -> int | None:
    """For the first bytes of a connection: the size of the whole request when they begin
    with a score request's complete head of a plain Content-Length (head and body), else None
    (another request, a head not all in, a chunked or unsized body)."""
    if not data.startswith(_SCORE_HEADS):
        return None
    end = data.find(b"\r\n\r\n", 0, MAX_HEAD_BYTES + 4)
    if end < 0:
        return None
    head = data[:end]
    length = _content_length(head)
    if length < 0 or b"transfer-encoding" in head.lower():
        return None
    return end + 4 + length


def guarded_protocol(
    header_timeout_s: float,
    body_timeout_s: float,
    max_connections: int,
    admission: HttpAdmission | None = None,
) -> type[asyncio.Protocol]:
    """uvicorn's h11 protocol with the connection bounds of the module docstring.

    - A connection must send a complete request head within `header_timeout_s` of opening,
      or of its previous response (keep-alive), else it is closed.
    - A body still arriving `body_timeout_s` + 5 s after its head closes the connection (the
      score route answers 408 at `body_timeout_s` already; this covers every route).
    - Past `max_connections` open connections, a new one evicts the connection that has been
      waiting for a request head the longest (sparing, for `SPARED_S`, the ones not read yet:
      up to three times the bound may be open while a burst of new ones is read); when none is
      waiting (every one is in a request), the new one is closed as soon as it is accepted.
    - With `admission` (the app's), a score request past its bound is answered 429 as soon as
      its head is in.
    Refusals are logged at most once per 10 s, as one line.
    """
    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    refused_log = RateLimitedLog()
    evicted_log = RateLimitedLog()
    timeout_log = RateLimitedLog()
    waiting: dict[Any, None] = {}  # connections waiting for a head, oldest first

    class GuardedH11Protocol(H11Protocol):
        _timer: asyncio.TimerHandle | None = None
        _timer_state: object = None
        _heard = False  # bytes came in since it began waiting for this head
        _since = 0.0  # when it began waiting for this head (loop time)

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            if self.config.h11_max_incomplete_event_size != MAX_HEAD_BYTES:  # HttpServer's has
                self.conn = h11.Connection(h11.SERVER, max_incomplete_event_size=MAX_HEAD_BYTES)
            self._shared_state = self.app_state
            self._ticket: Ticket | None = None

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            if admission is not None:  # its first request's slot, if taken at the accept
                sock = transport.get_extra_info("socket")
                self._ticket = None if sock is None else admission.claim(sock.fileno())
            if len(self.connections) > max_connections:
                victim = self._victim()
                if victim is not None:
                    evicted_log(
                        "HTTP: %d connections are open; closing the ones waiting longest "
                        "for a request head",
                        max_connections,
                    )
                    victim._evict()
                elif not waiting or len(self.connections) > 3 * max_connections:
                    refused_log(
                        "HTTP: %d connections are in requests; closing new ones", max_connections
                    )
                    transport.abort()
                    return
                # else over the bound for a moment: the ones not yet read become evictable
            self._watch()

        def data_received(self, data: bytes) -> None:
            if self.conn.their_state is h11.IDLE and (
                self._head_too_large(data) or self._refused_early(data)
            ):
                return
            self._heard = True
            try:
                super().data_received(data)
            finally:
                self.app_state = self._shared_state  # the ticket went with this request only
            self._watch()

        def _free_ticket(self) -> None:
            if self._ticket is not None:
                self._ticket.release()
                self._ticket = None

        def _refused_early(self, data: bytes) -> bool:
            """A score request whose whole head came in one read: answered 429 here and closed
            while every HTTP scoring slot is taken; else, when its whole body came too, it
            takes its slot now (handed to the route as `request.state.http_slot`), so that a
            burst is refused from its first request past the bound."""
            if admission is None or not data.startswith(_SCORE_HEADS):
                return False
            end = data.find(b"\r\n\r\n")
            if self.conn.trailing_data[0] or end < 0:
                return False
            if self._ticket is not None:  # its slot was taken at the accept (`listener`)
                self.app_state = {**self._shared_state, "http_slot": self._ticket}
                return False
            refusal = admission.early_refusal()
            if refusal is not None:
                self._cancel()
                self.transport.write(refusal)
                self.transport.close()
                return True
            if len(data) - end - 4 >= _content_length(data[:end]) >= 0:
                self._ticket = admission.ticket()
                self.app_state = {**self._shared_state, "http_slot": self._ticket}
            return False

        def _answer(self, reject: Reject) -> None:
            self._cancel()
            self.transport.write(raw_response(reject))
            self.transport.close()

        def _head_too_large(self, data: bytes) -> bool:
            """Answer 431 and close when the head being received passes MAX_HEAD_BYTES."""
            buffered = self.conn.trailing_data[0]
            if len(buffered) + len(data) <= MAX_HEAD_BYTES:
                return False
            if b"\r\n\r\n" in (buffered + data)[: MAX_HEAD_BYTES + 4]:
                return False  # the head is complete and within bounds; body bytes follow
            self._answer(Reject(431, f"the request head exceeds {MAX_HEAD_BYTES} bytes"))
            return True

        def on_response_complete(self) -> None:
            self._free_ticket()
            super().on_response_complete()
            self._heard = True  # a keep-alive connection waiting for its next head
            self._watch()

        def connection_lost(self, exc: Exception | None) -> None:
            self._free_ticket()
            self._cancel()
            super().connection_lost(exc)

        def _victim(self) -> Any:
            """The connection waiting longest for a head that may be evicted, or None."""
            spared_since = self.loop.time() - SPARED_S
            for conn in waiting:
                if conn._heard or conn._since <= spared_since:
                    return conn
            return None

        def _evict(self) -> None:
            self._cancel()
            self.connections.discard(self)  # uvicorn discards again when the loss arrives
            self.transport.abort()

        def _cancel(self) -> None:
            waiting.pop(self, None)
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None
                self._timer_state = None

        def _watch(self) -> None:
            """(Re)arm the timer for the state the client is in: sending a head, or a body."""
            state = self.conn.their_state
            if state is self._timer_state or self.transport.is_closing():
                return
            self._cancel()
            if state is h11.IDLE:
                waiting[self] = None
                self._since = self.loop.time()
                self._arm(state, header_timeout_s, "request head")
            elif state is h11.SEND_BODY:
                self._arm(state, body_timeout_s + 5.0, "request body")

        def _arm(self, state: object, seconds: float, what: str) -> None:
            self._timer_state = state
            self._timer = self.loop.call_later(seconds, self._expire, state, seconds, what)

        def _expire(self, state: object, seconds: float, what: str) -> None:
            self._timer = None
            self._timer_state = None
            waiting.pop(self, None)
            if self.conn.their_state is not state or self.transport.is_closing():
                self._watch()
                return
            timeout_log("HTTP: closed a connection whose %s took over %g s", what, seconds)
            self.transport.close()

    return GuardedH11Protocol


async def _until_disconnected(request: Request) -> None:
    """Return when the client hangs up (the body has been read: only that message is left)."""
    try:
        while (await request.receive())["type"] != "http.disconnect":
            pass
    except Exception:  # cannot watch this connection: never report a disconnect
        await asyncio.Event().wait()


async def await_result(request: Request, future: futures.Future[Any], timeout: float | None) -> Any:
    """Await the batcher's future; dropping the work if the client leaves or time runs out."""
    result = asyncio.wrap_future(future)
    gone: asyncio.Future[Any] = asyncio.ensure_future(_until_disconnected(request))
    try:
        done, _ = await asyncio.wait(
            {result, gone}, timeout=timeout, return_when=asyncio.FIRST_COMPLETED
        )
    finally:
        gone.cancel()
    if result not in done:
        result.cancel()  # cancels `future` too, so the batcher skips it if not yet started
        if gone in done:
            raise rejected(futures.CancelledError())
        raise rejected(DeadlineExpired())
    if result.cancelled():
        raise rejected(futures.CancelledError())
    try:
        return result.result()
    except Exception as e:
        raise rejected(e) from None
