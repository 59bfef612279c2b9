"""Issue #22's HTTP probes against a real `tadpole serve` at its default settings (mock
scorers with a model time per call, `--http-port`); part of `tadpole bench hostile`.

- `trickle` (probe 1): 5 connections declare a 64 MiB body and send a byte every 3 s while
  good gRPC and HTTP clients score: the fraction of good calls served on each protocol.
- `http-overload` (probe 5): 300 HTTP clients, each sending its next request as soon as the
  last is answered (1 s after a 429, as its Retry-After says, so the refused ones come back
  together, a burst a second): the time from the start to the first 429, the p50/p99 time to
  a refusal (from the call's start, its connect included, to the status line), the share of
  calls served and answered, the statuses and the load average.
- `slowloris` (probe 5): 1500 sockets that send half a request head and reconnect as soon as
  they are closed, beside good HTTP clients: the fraction of good requests served.
- `heads` (probe 7b): a request with a 100 KB header: its status.
- `metrics` (probe 7c): a fresh server whose gRPC health is polled from its start; the first
  GET /metrics after health says SERVING: answered or refused.
Traffic goes to 127.0.0.1 only.
"""

from __future__ import annotations

import asyncio
import os
import resource
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable

import grpc
import msgpack
import numpy as np

from tadpole.protos import reward_pb2

SCORE = "/tadpole.v1.RewardService/Score"
_BATCH = np.zeros((1, 64, 64, 3), np.uint8)
BODY = msgpack.packb(
    {"prompt": "a person standing", "frames": _BATCH.tobytes(), "shape": list(_BATCH.shape)},
    use_bin_type=True,
)
REQUEST = (
    b"POST /v1/score HTTP/1.1\r\nHost: bench\r\nContent-Type: application/msgpack\r\n"
    b"Connection: close\r\nContent-Length: %d\r\n\r\n%s" % (len(BODY), BODY)
)


def raise_fd_limit() -> int:
    """Lift this process's (and its children's) open-file limit to the hard limit."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < hard:
        resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    return resource.getrlimit(resource.RLIMIT_NOFILE)[0]


async def http_call(port: int, data: bytes = REQUEST, timeout: float = 30.0) -> str:
    """One request on its own connection: the status ("429"), or what went wrong.

    On the loop's bare socket calls (no transport, stream or task of its own): in a burst of
    hundreds of calls at once, this client's own work is what each one waits behind, so it
    is kept small beside the server's, whose time it is meant to measure."""
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setblocking(False)
    try:
        try:
            async with asyncio.timeout(timeout):
                await loop.sock_connect(sock, ("127.0.0.1", port))
        except (OSError, TimeoutError):
            return "connect failed"
        answer = b""
        try:
            async with asyncio.timeout(timeout):
                await loop.sock_sendall(sock, data)
                while b"\n" not in answer:
                    chunk = await loop.sock_recv(sock, 65536)
                    if not chunk:
                        break
                    answer += chunk
        except TimeoutError:
            return "timeout"
        except OSError:
            if not answer:
                return "reset"
        line = answer.split(b"\n", 1)[0]
        return line.split(b" ", 2)[1].decode() if line.startswith(b"HTTP/") else "closed"
    finally:
        sock.close()


def percentile_ms(values: list[float], q: float) -> str:
    return f"{np.percentile(values, q) * 1000:.0f} ms" if values else "n/a"


def _grpc_scorer(address: str) -> Callable[[], str]:
    channel = grpc.insecure_channel(address)
    score = channel.unary_unary(
        SCORE,
        request_serializer=reward_pb2.ScoreRequest.SerializeToString,
        response_deserializer=reward_pb2.ScoreResponse.FromString,
    )
    request = reward_pb2.ScoreRequest(
        prompt="a person standing", frames=_BATCH.tobytes(), shape=list(_BATCH.shape)
    )

    def call() -> str:
        try:
            score(request, timeout=10)
            return "OK"
        except grpc.RpcError as e:
            code = e.code()
            return code.name if code is not None else "UNKNOWN"

    return call


def trickle(address: str, port: int, seconds: float, n: int = 5) -> dict[str, float]:
    """Probe 1; returns the served fraction per protocol."""
    stop = threading.Event()
    head = (
        b"POST /v1/score HTTP/1.1\r\nHost: bench\r\nContent-Type: application/msgpack\r\n"
        b"Content-Length: %d\r\n\r\n" % (64 * 2**20)
    )

    def slow() -> None:
        with socket.create_connection(("127.0.0.1", port), timeout=60) as s:
            s.sendall(head)
            while not stop.wait(3.0):
                try:
                    s.sendall(b"\x00")
                except OSError:
                    return

    tallies: dict[str, Counter[str]] = {"grpc": Counter(), "http": Counter()}

    def good(kind: str) -> None:
        call = _grpc_scorer(address) if kind == "grpc" else None
        while not stop.is_set():
            status = call() if call else asyncio.run(http_call(port, timeout=10))
            tallies[kind][status] += 1

    threads = [threading.Thread(target=slow, daemon=True) for _ in range(n)]
    threads += [threading.Thread(target=good, args=(k,), daemon=True) for k in ("grpc", "http")]
    for t in threads:
        t.start()
    time.sleep(seconds)
    stop.set()
    for t in threads:
        t.join(30)
    served = {k: (c["OK"] + c["200"]) / max(1, sum(c.values())) for k, c in tallies.items()}
    print(
        f"  trickle: {n} bodies declaring 64 MiB, a byte every 3 s, for {seconds:g} s: served "
        f"gRPC {served['grpc']:.0%} of {sum(tallies['grpc'].values())}, HTTP "
        f"{served['http']:.0%} of {sum(tallies['http'].values())} "
        f"({dict(tallies['grpc'])}, {dict(tallies['http'])}); "
        f"load average {os.getloadavg()[0]:.2f}"
    )
    return served


def http_overload(port: int, clients: int, seconds: float) -> dict[str, float]:
    """Probe 5 (overload); returns first_429_s and p99_refusal_s."""

    async def run() -> tuple[list[tuple[float, float, str]], float]:
        results: list[tuple[float, float, str]] = []
        started = time.monotonic()
        until = started + seconds

        async def client() -> None:
            while time.monotonic() < until:
                sent = time.monotonic()
                status = await http_call(port, timeout=30)
                results.append((sent, time.monotonic(), status))
                if status == "429":
                    await asyncio.sleep(1.0)  # as its Retry-After says

        await asyncio.gather(*(client() for _ in range(clients)))
        return results, started

    load_before = os.getloadavg()[0]
    results, started = asyncio.run(run())
    statuses = Counter(s for _, _, s in results)
    refusals = [done - sent for sent, done, s in results if s == "429"]
    served = [done - sent for sent, done, s in results if s == "200"]
    first = min((done - started for _, done, s in results if s == "429"), default=float("nan"))
    p99 = float(np.percentile(refusals, 99)) if refusals else float("nan")
    answered = (statuses["200"] + statuses["429"]) / max(1, len(results))
    print(
        f"  http-overload: {clients} clients for {seconds:g} s: first 429 at "
        f"{first * 1000:.0f} ms; time to a refusal p50 {percentile_ms(refusals, 50)}, p99 "
        f"{p99 * 1000:.0f} ms; served p50 {percentile_ms(served, 50)}, p99 "
        f"{percentile_ms(served, 99)}; served {statuses['200'] / max(1, len(results)):.0%} "
        f"of {len(results)} calls, answered (200 or 429) {answered:.0%}; {dict(statuses)}; "
        f"load average {load_before:.2f} -> {os.getloadavg()[0]:.2f}"
    )
    return {"first_429_s": first, "p99_refusal_s": p99, "answered": answered}


def slowloris(port: int, sockets: int, seconds: float, good: int = 8) -> float:
    """Probe 5 (reconnecting slowloris); returns the served fraction of good requests."""

    async def run() -> tuple[Counter[str], int]:
        until = time.monotonic() + seconds
        statuses: Counter[str] = Counter()
        connects = 0

        async def loris() -> None:
            nonlocal connects
            while time.monotonic() < until:
                try:
                    reader, writer = await asyncio.open_connection("127.0.0.1", port)
                except OSError:
                    await asyncio.sleep(0.01)
                    continue
                connects += 1
                try:
                    writer.write(b"POST /v1/score HTTP/1.1\r\nHost: bench\r\nX-Slow: ")
                    await asyncio.wait_for(reader.read(), max(0.01, until - time.monotonic()))
                except (OSError, TimeoutError):
                    pass
                finally:
                    writer.close()

        async def client() -> None:
            await asyncio.sleep(min(1.0, seconds / 4))  # the lorises hold the bound first
            while time.monotonic() < until:
                statuses[await http_call(port, timeout=10)] += 1

        await asyncio.gather(*(loris() for _ in range(sockets)), *(client() for _ in range(good)))
        return statuses, connects

    statuses, connects = asyncio.run(run())
    fraction = statuses["200"] / max(1, sum(statuses.values()))
    print(
        f"  slowloris: {sockets} reconnecting sockets ({connects} connections) for "
        f"{seconds:g} s: good requests served {fraction:.0%} of {sum(statuses.values())} "
        f"({dict(statuses)}); load average {os.getloadavg()[0]:.2f}"
    )
    return fraction


def big_head(port: int, size: int = 100_000) -> str:
    """Probe 7b; returns the status."""
    data = f"GET /healthz HTTP/1.1\r\nHost: bench\r\nX-Big: {'a' * size}\r\n\r\n".encode()
    status = asyncio.run(http_call(port, data))
    print(f"  heads: a {size // 1000} KB request header: {status}")
    return status


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def metrics_at_serving(pythonpath: str | None = None, timeout_s: float = 300.0) -> str:
    """Probe 7c: start a server, poll its gRPC health; GET /metrics at the first SERVING."""
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    grpc_port, http_port = _free_port(), _free_port()
    env = {k: v for k, v in os.environ.items() if k != "TADPOLE_TOKEN"}
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    argv = [sys.executable, "-m", "tadpole", "serve", "--scorer", "mock", "--no-warmup"]
    argv += ["--port", str(grpc_port), "--http-port", str(http_port)]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, env=env)
    channel = grpc.insecure_channel(f"127.0.0.1:{grpc_port}")
    health = health_pb2_grpc.HealthStub(channel)
    result = "server never said SERVING"
    try:
        until = time.monotonic() + timeout_s
        while time.monotonic() < until and proc.poll() is None:
            try:
                answer = health.Check(health_pb2.HealthCheckRequest(), timeout=1)
            except grpc.RpcError:
                time.sleep(0.005)
                continue
            if answer.status == health_pb2.HealthCheckResponse.SERVING:
                get = b"GET /metrics HTTP/1.1\r\nHost: bench\r\nConnection: close\r\n\r\n"
                result = asyncio.run(http_call(http_port, get, timeout=10))
                break
    finally:
        channel.close()
        proc.kill()
        proc.wait()
    print(f"  metrics: GET /metrics the moment gRPC health says SERVING: {result}")
    return result
