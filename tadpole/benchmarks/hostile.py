"""Hostile and heavy clients against a real `tadpole serve` (issue #14's closing figures).

One server process (mock scorers, 250 ms per model call, max batch 1, max queue 64, the
default 64 threads) meets, in turn:

1. `--garbage` one-byte gRPC messages (16 senders): the server's RSS before and after, and
   the status they got;
2. `--idle-streams` ScoreVideo streams that never send a start message: the latency and
   status of Score calls made while they are open;
3. overload at twice the capacity (128 concurrent Score calls, 5 s deadline; then 128 HTTP
   requests): the time to the first refusal and the statuses;
4. two streams of garbage and two silent ones, then SIGTERM: the time to exit.

Then, against a second server at its default settings, issue #22's HTTP probes
(`tadpole.benchmarks.hostile_http`): trickled 64 MiB bodies, 300 clients' overload, a
reconnecting slowloris, a 100 KB header, and /metrics the moment health says SERVING.

`--server-pythonpath DIR` runs the server from another source tree, e.g. an old checkout
(`git archive REV | tar -x -C DIR`, then `python DIR/tadpole/protos/build.py`), so the same
run prints before and after figures on the same machine. Traffic goes to 127.0.0.1 only.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import grpc
import numpy as np
import numpy.random  # noqa: F401  (np.random loads lazily, and its first use from several threads at once recurses)

from tadpole.protos import reward_pb2, video_pb2

SCORE = "/tadpole.v1.RewardService/Score"
SCORE_VIDEO = "/tadpole.v1.VideoRewardService/ScoreVideo"


class ServerProcess:
    """`tadpole serve` in a subprocess (optionally from another source tree)."""

    def __init__(self, args: list[str], pythonpath: str | None = None, ready_s: float = 300.0):
        self.tmp = tempfile.TemporaryDirectory()
        port_file = Path(self.tmp.name) / "port"
        env = {k: v for k, v in os.environ.items() if k != "TADPOLE_TOKEN"}
        env["OMP_NUM_THREADS"] = "1"
        if pythonpath:
            env["PYTHONPATH"] = pythonpath
        argv = [sys.executable, "-m", "tadpole", "serve", "--port", "0"]
        argv += ["--port-file", str(port_file), "--no-warmup", *args]
        self.proc = subprocess.Popen(
            argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
        )
        self.http_port: int | None = None
        assert self.proc.stdout is not None
        until = time.monotonic() + ready_s
        for line in self.proc.stdout:
            m = re.search(r"HTTP on https?://[^:]+:(\d+)", line)
            if m:
                self.http_port = int(m.group(1))
            if "SERVING" in line:
                break
            if time.monotonic() > until:
                break
        else:
            raise RuntimeError(f"tadpole serve exited with {self.proc.wait()} before SERVING")
        self.port = int(port_file.read_text())
        self.address = f"127.0.0.1:{self.port}"
        self._drain = threading.Thread(target=self._read_rest, daemon=True)
        self.log_lines = 0
        self.log_bytes = 0
        self.tail: list[str] = []
        self._drain.start()

    def _read_rest(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.log_lines += 1
            self.log_bytes += len(line)
            self.tail = (self.tail + [line.rstrip()])[-5:]

    def rss_mb(self) -> float:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
        return float("nan")

    def fds(self) -> int:
        return len(os.listdir(f"/proc/{self.proc.pid}/fd"))

    def stop(self, timeout_s: float = 90.0) -> tuple[float, int | None]:
        """SIGTERM; (seconds to exit, exit code), or (timeout, None) if it hung (then killed)."""
        started = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        try:
            code: int | None = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            code = None
            self.proc.kill()
            self.proc.wait()
        self.tmp.cleanup()
        return time.monotonic() - started, code

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.tmp.cleanup()


def code_of(e: grpc.RpcError) -> str:
    code = e.code()
    return code.name if code is not None else "UNKNOWN"


def score_request(frames: int = 1, side: int = 64) -> reward_pb2.ScoreRequest:
    batch = np.random.default_rng(0).integers(0, 256, (frames, side, side, 3), dtype=np.uint8)
    return reward_pb2.ScoreRequest(
        prompt="a person standing", frames=batch.tobytes(), shape=list(batch.shape)
    )


def garbage(server: ServerProcess, n: int) -> None:
    channel = grpc.insecure_channel(server.address)
    raw = channel.unary_unary(SCORE, response_deserializer=reward_pb2.ScoreResponse.FromString)
    codes: Counter[str] = Counter()
    lock = threading.Lock()

    def send(k: int) -> None:
        local: Counter[str] = Counter()
        for _ in range(k):
            try:
                raw(b"\xff", timeout=30)
                local["OK"] += 1
            except grpc.RpcError as e:
                local[code_of(e)] += 1
        with lock:
            codes.update(local)

    before, lines_before = server.rss_mb(), server.log_lines
    started = time.monotonic()
    threads = [threading.Thread(target=send, args=(n // 16,)) for _ in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    took = time.monotonic() - started
    time.sleep(1.0)
    after = server.rss_mb()
    channel.close()
    print(
        f"  {n} garbage messages in {took:.1f} s: RSS {before:.0f} -> {after:.0f} MB "
        f"({(after - before) * 1024 / max(1, n):+.1f} KB each); answered {dict(codes)}; "
        f"{server.log_lines - lines_before} log lines"
    )


def idle_streams(server: ServerProcess, n: int, calls: int = 5) -> None:
    channel = grpc.insecure_channel(server.address)
    raw = channel.stream_stream(
        SCORE_VIDEO, response_deserializer=video_pb2.VideoResponse.FromString
    )
    release = threading.Event()

    def silence():
        release.wait(600)
        yield from ()

    streams = [raw(silence(), timeout=600) for _ in range(n)]
    time.sleep(1.0)  # let them all arrive at the server
    score = grpc.insecure_channel(server.address).unary_unary(
        SCORE,
        request_serializer=reward_pb2.ScoreRequest.SerializeToString,
        response_deserializer=reward_pb2.ScoreResponse.FromString,
    )
    latencies: list[float] = []
    codes: Counter[str] = Counter()
    for _ in range(calls):
        started = time.monotonic()
        try:
            score(score_request(), timeout=5)
            codes["OK"] += 1
        except grpc.RpcError as e:
            codes[code_of(e)] += 1
        latencies.append(time.monotonic() - started)
    refused = sum(1 for s in streams if s.done() and s.code() == grpc.StatusCode.RESOURCE_EXHAUSTED)
    release.set()
    for s in streams:
        s.cancel()
    channel.close()
    print(
        f"  Score with {n} idle streams open: median {statistics.median(latencies) * 1000:.0f} "
        f"ms, max {max(latencies) * 1000:.0f} ms, {dict(codes)}; streams refused at once: "
        f"{refused}"
    )


def overload(server: ServerProcess, n: int = 128, deadline_s: float = 5.0) -> None:
    channel = grpc.insecure_channel(server.address)
    score = channel.unary_unary(
        SCORE,
        request_serializer=reward_pb2.ScoreRequest.SerializeToString,
        response_deserializer=reward_pb2.ScoreResponse.FromString,
    )
    request = score_request()
    started = time.monotonic()
    calls = [score.future(request, timeout=deadline_s) for _ in range(n)]
    first: list[float] = []
    codes: Counter[str] = Counter()

    def done(f: grpc.Future) -> None:
        code = f.code()
        if code == grpc.StatusCode.RESOURCE_EXHAUSTED:
            first.append(time.monotonic() - started)

    for c in calls:
        c.add_done_callback(done)
    for c in calls:
        code = c.code()  # blocks until done
        codes[code.name if code is not None else "UNKNOWN"] += 1
    channel.close()
    when = f"{min(first) * 1000:.0f} ms" if first else f"none within the {deadline_s:g} s deadline"
    print(f"  gRPC, {n} concurrent Score calls: first refusal {when}; {dict(codes)}")
    if server.http_port is not None:
        time.sleep(2.0)  # the gRPC calls' leftovers drain from the queue first
        http_overload(server.http_port, n, deadline_s)


def http_overload(port: int, n: int, deadline_s: float) -> None:
    """n requests sent at once on n connections opened beforehand (so the client's own
    connection set-up does not spread the arrivals); the time to the first 429."""
    import selectors
    import socket

    import msgpack

    batch = np.zeros((1, 64, 64, 3), np.uint8)
    body = msgpack.packb(
        {"prompt": "a person standing", "frames": batch.tobytes(), "shape": [1, 64, 64, 3]},
        use_bin_type=True,
    )
    head = (
        f"POST /v1/score HTTP/1.1\r\nHost: bench\r\nContent-Type: application/msgpack\r\n"
        f"X-Timeout-Seconds: {deadline_s:g}\r\nContent-Length: {len(body)}\r\n"
        "Connection: close\r\n\r\n"
    ).encode()
    conns = [socket.create_connection(("127.0.0.1", port), timeout=60) for _ in range(n)]
    selector = selectors.DefaultSelector()
    started = time.monotonic()
    for c in conns:
        c.sendall(head + body)
        c.setblocking(False)
        selector.register(c, selectors.EVENT_READ)
    statuses: Counter[str] = Counter()
    first: float | None = None
    pending = set(conns)
    until = time.monotonic() + 4 * deadline_s + 30
    while pending and time.monotonic() < until:
        for key, _ in selector.select(timeout=1.0):
            c = next(conn for conn in pending if conn is key.fileobj)
            data = c.recv(65536)
            status = data.split(b" ", 2)[1].decode() if data.startswith(b"HTTP/") else "closed"
            statuses[status] += 1
            if status == "429" and first is None:
                first = time.monotonic() - started
            selector.unregister(c)
            c.close()
            pending.discard(c)
    for c in pending:
        statuses["no answer"] += 1
        c.close()
    when = f"{first * 1000:.0f} ms" if first is not None else "none"
    print(f"  HTTP, {n} requests sent at once: first 429 {when}; {dict(statuses)}")


def shutdown_after_stream_garbage(server: ServerProcess) -> None:
    channel = grpc.insecure_channel(server.address)
    raw = channel.stream_stream(
        SCORE_VIDEO, response_deserializer=video_pb2.VideoResponse.FromString
    )
    release = threading.Event()

    def garbage_then_silence():
        yield b"\xff"
        yield b"\x0a\xff\xff"
        release.wait(600)

    def silence():
        release.wait(600)
        yield from ()

    streams = [raw(garbage_then_silence(), timeout=600) for _ in range(2)]
    streams += [raw(silence(), timeout=600) for _ in range(2)]
    time.sleep(1.0)
    took, code = server.stop()
    release.set()
    for s in streams:
        s.cancel()
    what = f"exit code {code}" if code is not None else "HUNG (killed)"
    print(f"  SIGTERM after stream garbage: {took:.1f} s, {what}")


HTTP_PHASES = ("trickle", "http-overload", "slowloris", "heads", "metrics")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tadpole bench hostile", description=__doc__)
    p.add_argument("--garbage", type=int, default=15_000, help="one-byte gRPC messages")
    p.add_argument("--idle-streams", type=int, default=100, help="silent ScoreVideo streams")
    p.add_argument(
        "--server-pythonpath",
        default=None,
        help="run the server from this source tree (PYTHONPATH), e.g. an old checkout",
    )
    p.add_argument("--label", default="this tree", help="what the figures are of")
    p.add_argument(
        "--phases",
        default="garbage,idle,overload,shutdown," + ",".join(HTTP_PHASES),
        help="which of garbage, idle, overload, shutdown (a server with max batch 1, max "
        "queue 64) and " + ", ".join(HTTP_PHASES) + " (a server at its defaults) to run",
    )
    p.add_argument("--trickle-s", type=float, default=30.0, help="trickle: how long")
    p.add_argument("--clients", type=int, default=300, help="http-overload: HTTP clients")
    p.add_argument("--overload-s", type=float, default=5.0, help="http-overload: how long")
    p.add_argument("--lorises", type=int, default=1500, help="slowloris: reconnecting sockets")
    p.add_argument("--loris-s", type=float, default=10.0, help="slowloris: how long")
    p.add_argument(
        "--model-ms", type=float, default=50.0, help="the defaults server's mock model time"
    )
    args = p.parse_args(argv)
    phases = set(args.phases.split(","))
    unknown = phases - {"garbage", "idle", "overload", "shutdown", *HTTP_PHASES}
    if unknown:
        p.error(f"unknown phases: {', '.join(sorted(unknown))}")
    if phases & {"garbage", "idle", "overload", "shutdown"}:
        limited(args, phases)
    if phases & set(HTTP_PHASES):
        at_defaults(args, phases)
    return 0


def limited(args: argparse.Namespace, phases: set[str]) -> None:
    server_args = ["--scorer", "mock", "--video-scorer", "mock", "--http-port", "0"]
    server_args += ["--mock-latency-ms", "250", "--max-batch", "1", "--max-queue", "64"]
    server = ServerProcess(server_args, args.server_pythonpath)
    print(f"hostile clients vs tadpole serve ({args.label}), pid {server.proc.pid}:")
    try:
        print(f"  start: RSS {server.rss_mb():.0f} MB, {server.fds()} fds")
        if "garbage" in phases:
            garbage(server, args.garbage)
        if "idle" in phases:
            idle_streams(server, args.idle_streams)
        if "overload" in phases:
            overload(server)
        print(f"  before shutdown: RSS {server.rss_mb():.0f} MB, {server.fds()} fds")
        if "shutdown" in phases:
            shutdown_after_stream_garbage(server)
    finally:
        server.kill()


def at_defaults(args: argparse.Namespace, phases: set[str]) -> None:
    """Issue #22's HTTP probes against a server at its defaults (`hostile_http`)."""
    from tadpole.benchmarks import hostile_http as probes

    limit = probes.raise_fd_limit()
    server_args = ["--scorer", "mock", "--video-scorer", "mock", "--http-port", "0"]
    server = ServerProcess(
        server_args + ["--mock-latency-ms", f"{args.model_ms:g}"], args.server_pythonpath
    )
    assert server.http_port is not None
    print(
        f"hostile HTTP clients vs tadpole serve at its defaults ({args.label}; mock model "
        f"{args.model_ms:g} ms a call; {limit} fds allowed), pid {server.proc.pid}:"
    )
    try:
        if "trickle" in phases:
            probes.trickle(server.address, server.http_port, args.trickle_s)
        if "http-overload" in phases:
            probes.http_overload(server.http_port, args.clients, args.overload_s)
        if "slowloris" in phases:
            probes.slowloris(server.http_port, args.lorises, args.loris_s)
        if "heads" in phases:
            probes.big_head(server.http_port)
        print(f"  after: RSS {server.rss_mb():.0f} MB, {server.fds()} fds")
    finally:
        server.kill()
    if "metrics" in phases:
        probes.metrics_at_serving(args.server_pythonpath)


if __name__ == "__main__":
    raise SystemExit(main())
