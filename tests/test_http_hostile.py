"""Issue #22's HTTP probes as bounded loopback tests (real uvicorn, real gRPC, mock scorer).

- probe 1: bodies that declare 64 MiB and trickle bytes hold only what arrived, so scoring
  goes on over both protocols;
- probe 5: overload is refused 429 at once at the default bound, before the body is read, by
  the listening socket itself when the request came whole; sockets that never send a request
  head cannot deny the clients that do;
- probe 7b: a 100 KB request head is refused 431.
Every wait is on an event or a counter, never on a sleep.
"""

from __future__ import annotations

import gc
import select
import socket

import grpc
import httpx
import msgpack
import numpy as np
from test_server_limits import GatedScorer, wait_until

from tadpole.common.serve_config import ServeConfig
from tadpole.protos import reward_pb2, reward_pb2_grpc
from tadpole.server.http import MAX_HEAD_BYTES, HttpServer, create_app
from tadpole.server.http.guard import HttpAdmission
from tadpole.server.http.listener import bind_listeners

PROMPT = "a person standing"
BATCH = np.zeros((1, 8, 8, 3), np.uint8)
BODY = msgpack.packb(
    {"prompt": PROMPT, "frames": BATCH.tobytes(), "shape": list(BATCH.shape)}, use_bin_type=True
)


def head(length: int, extra: str = "") -> bytes:
    return (
        f"POST /v1/score HTTP/1.1\r\nHost: x\r\nContent-Type: application/msgpack\r\n{extra}"
        f"Content-Length: {length}\r\n\r\n"
    ).encode()


def connect(port: int) -> socket.socket:
    return socket.create_connection(("127.0.0.1", port), timeout=60)


def answer(conn: socket.socket) -> bytes:
    """Everything the server sends until it closes (or the whole answer of Content-Length)."""
    data = b""
    while True:
        try:
            chunk = conn.recv(65536)
        except (ConnectionResetError, TimeoutError):
            return data
        if not chunk:
            return data
        data += chunk
        top, sep, rest = data.partition(b"\r\n\r\n")
        if sep:
            for line in top.split(b"\r\n"):
                if line.lower().startswith(b"content-length:"):
                    if len(rest) >= int(line.split(b":")[1]):
                        return data


def status_of(data: bytes) -> int:
    return int(data.split(b" ", 2)[1]) if data.startswith(b"HTTP/1.1 ") else 0


def score_once(port: int) -> int:
    conn = connect(port)
    try:
        conn.sendall(head(len(BODY), "Connection: close\r\n") + BODY)
        return status_of(answer(conn))
    finally:
        conn.close()


def test_declared_but_unsent_bytes_do_not_shut_out_scoring(serve):
    """Before: five connections declaring 64 MiB reserved the whole 256 MiB byte budget, and
    0 of 468 gRPC and 0 of 451 HTTP calls were served while they trickled."""
    server = serve(scorer="mock")
    config = server.config
    assert config.max_message_bytes == 64 * 2**20 and config.max_inflight_mb == 256  # defaults
    http = HttpServer(create_app(lambda: server.core))
    port = http.start()
    trickling = [connect(port) for _ in range(5)]
    try:
        for conn in trickling:
            conn.sendall(head(config.max_message_bytes) + b"\x00")
        wait_until(lambda: server.core.admission.bytes >= 5, "the trickled bytes arrived")
        assert server.core.admission.bytes < 64 * 1024  # what arrived, not what was declared
        stub = reward_pb2_grpc.RewardServiceStub(grpc.insecure_channel(f"127.0.0.1:{server.port}"))
        request = reward_pb2.ScoreRequest(
            prompt=PROMPT, frames=BATCH.tobytes(), shape=list(BATCH.shape)
        )
        grpc_ok = sum(len(stub.Score(request, timeout=60).rewards) == 1 for _ in range(20))
        http_ok = sum(score_once(port) == 200 for _ in range(20))
        assert (grpc_ok, http_ok) == (20, 20)
    finally:
        for conn in trickling:
            conn.close()
        http.stop()


def test_overload_is_refused_at_once_at_the_default_bound(serve):
    """Before: 300 clients got no 429 at all, only waits of 5-11 s and then resets. Now the
    request past `http_max_inflight` (64 by default) is answered 429 while the model is still
    held, so it never waited in the queue (one that came whole, by the listening socket; one
    whose body is not sent, at its head)."""
    scorer = GatedScorer()
    server = serve(scorer_factory=lambda: scorer)
    limit = ServeConfig().http_max_inflight
    assert server.config.http_max_inflight == limit == 64
    app = create_app(lambda: server.core)
    http = HttpServer(app, max_connections=4 * limit)
    port = http.start()
    held = [connect(port) for _ in range(limit)]
    try:
        for conn in held:
            conn.sendall(head(len(BODY)) + BODY)
        slots = app.state.admission.slots
        wait_until(lambda: slots.in_use == limit, "every HTTP scoring slot is taken")
        assert scorer.entered.wait(60)
        refused = connect(port)
        refused.sendall(head(len(BODY)) + BODY)
        data = answer(refused)
        assert status_of(data) == 429 and b"retry-after: 1" in data.lower()
        assert b"64 HTTP scoring requests are in progress" in data
        unsent = connect(port)  # its head declares a body it never sends
        unsent.sendall(head(10**6))
        assert status_of(answer(unsent)) == 429  # refused at its head: no body is awaited
        unsent.close()
        assert not scorer.gate.is_set()  # answered while the model was still held
        scorer.gate.set()
        assert [status_of(answer(conn)) for conn in held] == [200] * limit
        assert score_once(port) == 200  # the slots came back
    finally:
        scorer.gate.set()
        for conn in held:
            conn.close()
        http.stop()


def test_sockets_that_never_send_a_head_cannot_deny_good_requests(serve):
    """Before: a reconnecting slowloris (1500 sockets) denied 93% of good requests: they were
    closed on accept while the silent sockets held every connection. Now a new connection
    evicts the one waiting longest for a head."""
    server = serve(scorer="mock")
    http = HttpServer(create_app(lambda: server.core), max_connections=8)
    port = http.start()
    lorises = []
    try:
        served = 0
        for _ in range(30):  # the attacker reconnects at once, always holding the bound
            while len(lorises) < 8:
                conn = connect(port)
                conn.sendall(b"POST /v1/score HTTP/1.1\r\nHost: x\r\nX-Slow: ")
                lorises.append(conn)
            served += score_once(port) == 200
            lorises = [c for c in lorises if not closed_now(c)]
        assert served >= 27  # >= 90%; in practice every one
    finally:
        for conn in lorises:
            conn.close()
        http.stop()


def closed_now(conn: socket.socket) -> bool:
    """Whether the server has closed this connection (without waiting)."""
    conn.setblocking(False)
    try:
        return conn.recv(1) == b""
    except BlockingIOError:
        return False
    except ConnectionResetError:
        return True
    finally:
        conn.setblocking(True)


def test_connections_in_requests_are_not_evicted(serve):
    """At the bound with every connection inside a request, a new one is closed on accept."""
    server = serve(scorer="mock")
    http = HttpServer(create_app(lambda: server.core), max_connections=3)
    port = http.start()
    held = [connect(port) for _ in range(3)]
    try:
        for conn in held:
            conn.sendall(head(1000) + b"{")  # in a request: its body is on the way
        wait_until(lambda: server.core.admission.bytes >= 3, "the bodies started")
        extra = connect(port)
        assert answer(extra) == b""
        for conn in held:
            conn.sendall(b"\x00" * 999)
            assert status_of(answer(conn)) == 422  # their requests went on
    finally:
        for conn in held:
            conn.close()
        http.stop()


def test_a_request_head_over_the_limit_is_431(serve):
    """Before: 100 KB request heads were accepted."""
    server = serve(scorer="mock")
    http = HttpServer(create_app(lambda: server.core))
    port = http.start()
    try:
        for size in (100_000, MAX_HEAD_BYTES + 1):
            conn = connect(port)
            big = f"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: {'a' * size}\r\n\r\n"
            conn.sendall(big.encode())
            data = answer(conn)
            conn.close()
            assert status_of(data) == 431 and b"request head exceeds" in data, data[:200]
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:
            big = client.get("/healthz", headers={"X-Fine": "a" * (MAX_HEAD_BYTES // 2)})
            assert big.status_code == 200
    finally:
        http.stop()


def test_a_slot_taken_at_the_head_comes_back_when_the_route_never_runs(serve):
    """A score request that arrives whole takes its slot with its head; a 401 (no token) or a
    422 (bad query) answered before the route runs gives it back."""
    server = serve(scorer="mock")
    app = create_app(lambda: server.core, token="a-token-of-enough-length-0123456789")
    http = HttpServer(app)
    port = http.start()
    try:
        statuses = []
        for target in ("/v1/score", "/v1/score?timeout_s=-1"):
            for _ in range(3):
                conn = connect(port)
                request = head(len(BODY), "Connection: close\r\n").replace(
                    b"/v1/score", target.encode(), 1
                )
                if "timeout" in target:
                    request = request.replace(
                        b"Host: x\r\n",
                        b"Host: x\r\nAuthorization: Bearer a-token-of-enough-length-0123456789\r\n",
                    )
                conn.sendall(request + BODY)
                statuses.append(status_of(answer(conn)))
                conn.close()
        assert statuses == [401] * 3 + [422] * 3
        slots = app.state.admission.slots
        wait_until(lambda: slots.in_use == 0, "every slot came back")
    finally:
        http.stop()


def test_the_listener_refuses_a_whole_score_request_past_the_bound_at_the_accept():
    """Past the bound, a score request whose head and body came with its connection is
    answered 429 by the listening socket (no HTTP connection is made of it); one within the
    bound takes its slot there; anything else is handed on unread, to the connection guard."""
    refused: list[int] = []
    admission = HttpAdmission(lambda: 1, refused.append)
    (listener,) = bind_listeners("127.0.0.1", 0, 16, admission)
    port = listener.getsockname()[1]

    def accepted() -> socket.socket | None:
        """The next connection handed on, or None when the pending ones were all answered."""
        select.select([listener], [], [], 60)
        try:
            return listener.accept()[0]
        except BlockingIOError:
            return None

    clients = [connect(port) for _ in range(5)]
    try:
        clients[0].sendall(head(len(BODY)) + BODY)
        admitted = accepted()
        assert admitted is not None and admission.slots.in_use == 1  # its slot, taken here
        ticket = admission.claim(admitted.fileno())
        assert ticket is not None and admission.claim(admitted.fileno()) is None  # once

        clients[1].sendall(head(len(BODY)) + BODY)
        assert accepted() is None  # answered at the accept
        data = answer(clients[1])
        assert status_of(data) == 429 and b"retry-after: 1" in data.lower()
        assert b"1 HTTP scoring requests are in progress" in data and refused == [429]

        for client, sent in (
            (clients[2], b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n"),  # not scoring
            (clients[3], head(len(BODY))),  # its body is not in: the guard refuses at the head
        ):
            client.sendall(sent)
            conn = accepted()
            assert conn is not None and conn.recv(65536, socket.MSG_PEEK) == sent  # unread
            conn.close()
        assert refused == [429] and admission.slots.in_use == 1

        ticket.release()
        clients[4].sendall(head(len(BODY)) + BODY)
        unclaimed = accepted()
        assert unclaimed is not None and admission.slots.in_use == 1
        unclaimed.close()  # gone before any protocol claimed its slot
        del unclaimed
        gc.collect()
        assert admission.slots.in_use == 0  # the slot came back with the socket
        admitted.close()
    finally:
        for client in clients:
            client.close()
        listener.close()
