"""Batching gain: C concurrent clients sending single frames to a mock server with a simulated
per-batch latency (a GPU forward pass stand-in), with dynamic batching against --max-batch 1,
in alternating rounds. Prints the gain (median and range), the histogram of batch sizes (from
the server's /metrics), and a lone client's latency on both servers (batching must add no wait
for it). Beside them, the floor of grpcio itself on this machine: a bare echo server (no
tadpole code) answering the same clients' requests, and the gain that floor allows: a batch's
replies and the next requests are handled between model calls, so a cycle takes at least the
model's time plus `clients` calls at the echo server's rate.

    tadpole bench batching [--clients 16] [--latency-ms 20] [--seconds 4] [--rounds 3]
        [--size 64] [--max-delay-ms 5] [--settle-ms MS]
"""

from __future__ import annotations

import argparse
import os
import re
import socket
import statistics
import subprocess
import sys
import time
import urllib.request
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from tadpole.benchmarks.common import closed_loop, served
from tadpole.common.batcher import CALLER_HEADER

PROMPT = "a person standing"


@dataclass
class Round:
    fps: float
    buckets: dict[float, int]
    """Model calls with at most `le` frames (cumulative, the server's power-of-2 buckets)."""
    frames_per_call: float


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def batch_histogram(metrics_port: int) -> tuple[dict[float, int], float, float]:
    """(cumulative buckets, sum, count) of tadpole_batch_units from the server's /metrics."""
    with urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=30) as r:
        text = r.read().decode()
    buckets = {
        float(le): int(float(n))
        for le, n in re.findall(r'^tadpole_batch_units_bucket\{le="([^"]+)"\} (\S+)$', text, re.M)
        if le != "+Inf"
    }
    sums = [
        re.search(rf"^tadpole_batch_units_{kind} (\S+)$", text, re.M) for kind in ("sum", "count")
    ]
    if sums[0] is None or sums[1] is None:
        raise RuntimeError("the server's /metrics has no tadpole_batch_units histogram")
    total, count = float(sums[0].group(1)), float(sums[1].group(1))
    return buckets, total, count


def server_args(max_batch: int, latency_ms: float, delay_ms: float, settle_ms: float | None):
    return [
        "--scorer",
        "mock",
        "--mock-latency-ms",
        str(latency_ms),
        "--max-batch",
        str(max_batch),
        "--max-delay-ms",
        str(delay_ms),
        *(["--settle-ms", str(settle_ms)] if settle_ms is not None else []),
    ]


def measure(
    max_batch: int,
    clients: int,
    latency_ms: float,
    seconds: float,
    size: int,
    delay_ms: float,
    single_thread: bool = True,
    settle_ms: float | None = None,
) -> Round:
    """Frames/s for `clients` closed-loop clients against one server, and its batch sizes."""
    from tadpole.client import RewardClient

    frame = np.random.default_rng(0).integers(0, 256, (size, size, 3), dtype=np.uint8)
    port = free_port()
    args = [*server_args(max_batch, latency_ms, delay_ms, settle_ms), "--metrics-port", str(port)]
    # One torch thread in the server: the mock's tiny tensors gain nothing from more, and
    # spinning intra-op threads steal the 2 cores from the clients' gRPC calls.
    with served(*args, env={"OMP_NUM_THREADS": "1"} if single_thread else None) as address:
        pool = [RewardClient(address) for _ in range(clients)]
        try:
            for c in pool:  # connect and warm every channel
                c.score(frame, PROMPT, [0])
            before, sum0, count0 = batch_histogram(port)
            fps = closed_loop(clients, seconds, lambda i: len(pool[i].score(frame, PROMPT).rewards))
            after, sum1, count1 = batch_histogram(port)
        finally:
            for c in pool:
                c.close()
    buckets = {le: after[le] - before.get(le, 0) for le in after}
    calls = count1 - count0
    return Round(fps, buckets, (sum1 - sum0) / calls if calls else 0.0)


ECHO_METHOD = "/tadpole.bench.Echo/Call"
ECHO_REPLY = bytes(48)
"""About a one-frame ScoreResponse's size."""


def serve_echo(
    latency_ms: float | None = None,
    max_batch: int = 32,
    max_delay_ms: float = 5.0,
    settle_ms: float | None = None,
) -> None:
    """A bare grpcio server answering ECHO_METHOD; prints its port. With `latency_ms`, each
    call goes through tadpole's DynamicBatcher (as `tadpole serve --max-batch --max-delay-ms
    --settle-ms` sets it up, callers by metadata) to a sleep of that long per batch; else it is
    answered at once (no tadpole code at all)."""
    from concurrent import futures

    import grpc

    from tadpole.common.batcher import DynamicBatcher, grpc_caller
    from tadpole.common.grpc_server import Pools
    from tadpole.common.serve_config import ServeConfig

    c = ServeConfig()  # tadpole serve's defaults

    def answer(request: bytes, context: grpc.ServicerContext) -> bytes:
        return ECHO_REPLY

    if latency_ms is not None:
        settle = c.settle_ms if settle_ms is None else settle_ms

        def model(items: Sequence[bytes]) -> list[bytes]:
            time.sleep(latency_ms / 1000.0)
            return [ECHO_REPLY] * len(items)

        batcher: DynamicBatcher[bytes, bytes] = DynamicBatcher(
            model,
            max_batch=max_batch,
            max_delay_s=max_delay_ms / 1000.0,
            max_queue=c.max_queue,
            settle_s=None if settle is None else settle / 1000.0,
        )

        def answer(request: bytes, context: grpc.ServicerContext) -> bytes:
            return batcher.submit(request, 1, None, grpc_caller(context)).result()

    service, method = ECHO_METHOD.split("/")[1:]
    handler = grpc.method_handlers_generic_handler(
        service, {method: grpc.unary_unary_rpc_method_handler(answer)}
    )
    threads = Pools(work=c.threads - c.reserve_threads, quick=c.reserve_threads).threads  # as serve
    server = grpc.server(futures.ThreadPoolExecutor(threads))
    server.add_generic_rpc_handlers((handler,))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    print(port, flush=True)
    server.wait_for_termination()


def echo_rate(clients: int, seconds: float, size: int, *batching: Any) -> float:
    """Calls/s of `clients` closed-loop clients against `serve_echo(*batching)`, each call
    carrying a one-frame ScoreRequest's bytes and naming its caller, as RewardClient does."""
    import grpc

    from tadpole.client import build_request

    frame = np.zeros((1, size, size, 3), np.uint8)
    body = build_request(frame, PROMPT, [0], None, None, None, 0).SerializeToString()
    args = ", ".join(repr(b) for b in batching)
    code = f"from tadpole.benchmarks.batching import serve_echo; serve_echo({args})"
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        port = int(proc.stdout.readline())
        channels = [grpc.insecure_channel(f"127.0.0.1:{port}") for _ in range(clients)]
        calls = [c.unary_unary(ECHO_METHOD) for c in channels]
        callers = [((CALLER_HEADER, f"bench-{i}"),) for i in range(clients)]

        def call(i: int) -> int:
            calls[i](body, timeout=30, metadata=callers[i])
            return 1

        for i in range(clients):
            call(i)
        rate = closed_loop(clients, seconds, call)
        for c in channels:
            c.close()
        return rate
    finally:
        proc.kill()
        proc.wait()


def floor_fps(clients: int, latency_ms: float, echo_calls_per_s: float) -> float:
    """The most frames/s `clients` closed-loop single-frame clients can get when all are in one
    batch: each cycle is the model's time plus every client's call at grpcio's own rate (the
    replies and the next requests are handled between model calls)."""
    return clients / (latency_ms / 1000.0 + clients / echo_calls_per_s)


def lone_latency(max_batch: int, latency_ms: float, calls: int, a) -> list[float]:
    """Milliseconds per call of one client alone, back to back."""
    from tadpole.client import RewardClient

    frame = np.random.default_rng(0).integers(0, 256, (a.size, a.size, 3), dtype=np.uint8)
    env = {"OMP_NUM_THREADS": "1"}
    with served(*server_args(max_batch, latency_ms, a.max_delay_ms, a.settle_ms), env=env) as addr:
        with RewardClient(addr) as client:
            client.score(frame, PROMPT, [0])
            out = []
            for _ in range(calls):
                started = time.perf_counter()
                client.score(frame, PROMPT)
                out.append((time.perf_counter() - started) * 1000.0)
    return out


def histogram_lines(buckets: dict[float, int]) -> list[str]:
    """Power-of-2 buckets as 'a-b frames: n calls (share)' lines, empty buckets left out."""
    total = max(buckets.values(), default=0)
    lines, below, low = [], 0, 1
    for le in sorted(buckets):
        n = buckets[le] - below
        if n:
            span = f"{low}" if low == int(le) else f"{low}-{int(le)}"
            lines.append(f"    {span:>7} frames: {n:6d} calls ({n / total:5.1%})")
        below, low = buckets[le], int(le) + 1
    return lines


def spread(values: list[float]) -> str:
    return f"{statistics.median(values):8.1f} (range {min(values):.1f}-{max(values):.1f})"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tadpole bench batching",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--clients",
        type=int,
        default=16,
        help="concurrent clients, one frame per call (default: %(default)s)",
    )
    p.add_argument(
        "--latency-ms",
        type=float,
        default=20.0,
        help="mock model time per batch (default: %(default)s)",
    )
    p.add_argument("--seconds", type=float, default=4.0, help="per measurement")
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds of each setting")
    p.add_argument("--size", type=int, default=64, help="frame side in pixels")
    p.add_argument(
        "--max-batch",
        type=int,
        default=32,
        help="the batched server's --max-batch (vs 1) (default: %(default)s)",
    )
    p.add_argument(
        "--max-delay-ms",
        type=float,
        default=5.0,
        help="the server's --max-delay-ms (default: %(default)s)",
    )
    p.add_argument(
        "--settle-ms",
        type=float,
        default=None,
        help="the server's --settle-ms (unset: its default)",
    )
    p.add_argument(
        "--server-threads",
        choices=["one", "default"],
        default="one",
        help="torch threads in the server: one (OMP_NUM_THREADS=1) or torch's default",
    )
    p.add_argument("--lone-calls", type=int, default=200, help="calls of the lone client")
    a = p.parse_args(argv)
    one = a.server_threads == "one"
    rest = (a.seconds, a.size, a.max_delay_ms, one, a.settle_ms)
    plain, batched, echo, bare = [], [], [], []
    for _ in range(a.rounds):
        plain.append(measure(1, a.clients, a.latency_ms, *rest))
        batched.append(measure(a.max_batch, a.clients, a.latency_ms, *rest))
        echo.append(echo_rate(a.clients, a.seconds, a.size))
        batching = (a.latency_ms, a.max_batch, a.max_delay_ms, a.settle_ms)
        bare.append(echo_rate(a.clients, a.seconds, a.size, *batching))
    gains = [b.fps / u.fps for u, b in zip(plain, batched, strict=True)]
    floors = [floor_fps(a.clients, a.latency_ms, e) for e in echo]
    floor_gains = [f / u.fps for f, u in zip(floors, plain, strict=True)]
    bare_gains = [b / u.fps for b, u in zip(bare, plain, strict=True)]
    settle = "server default" if a.settle_ms is None else f"{a.settle_ms:g} ms"
    print(
        f"batching: {a.clients} clients, single {a.size}x{a.size} frames, mock scorer "
        f"{a.latency_ms:g} ms/batch, max delay {a.max_delay_ms:g} ms, settle {settle}, "
        f"server torch threads: {a.server_threads}; {a.rounds} alternating rounds of "
        f"{a.seconds:g} s"
    )
    print(f"  --max-batch 1:  {spread([r.fps for r in plain])} frames/s")
    print(f"  --max-batch {a.max_batch}: {spread([r.fps for r in batched])} frames/s")
    print(f"  batching gain:  {spread(gains)}x (target >= 12x quiet, >= 10x at load ~4)")
    print(f"  grpcio floor: a bare echo server (no tadpole code): {spread(echo)} calls/s")
    print(
        f"    so {a.clients} clients and a {a.latency_ms:g} ms batch allow at most "
        f"{spread(floors)} frames/s, a gain of {spread(floor_gains)}x"
    )
    print(
        f"  the same bare server through the batcher ({a.latency_ms:g} ms sleep, no other "
        f"tadpole code): {spread(bare)} frames/s, a gain of {spread(bare_gains)}x"
    )
    last = batched[-1]
    print(f"  batch sizes, last round ({last.frames_per_call:.1f} frames per model call):")
    for line in histogram_lines(last.buckets):
        print(line)
    ceiling = measure(a.max_batch, a.clients, 0.0, *rest)
    print(f"  call ceiling (same load, 0 ms model): {ceiling.fps:8.1f} frames/s")
    lone_plain = lone_latency(1, a.latency_ms, a.lone_calls, a)
    lone_batched = lone_latency(a.max_batch, a.latency_ms, a.lone_calls, a)
    for name, ms in (("--max-batch 1", lone_plain), (f"--max-batch {a.max_batch}", lone_batched)):
        q = np.percentile(ms, [50, 99])
        print(f"  lone client, {name}: p50 {q[0]:6.1f} ms, p99 {q[1]:6.1f} ms")
    print(f"  load average: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    return 0
