"""Soak: mixed good and bad traffic from many clients against a real `tadpole serve`.

`--clients` threads (64) send, for `--duration-s` (600), a mix of good gRPC Score calls, good
HTTP msgpack requests, short Video-TADPoLe streams, and bad traffic: unparseable gRPC
messages, invalid requests, malformed JSON, half-sent HTTP heads and garbage on video
streams. Everything goes to 127.0.0.1; the duration bounds the count. It prints the
server's RSS and open file descriptors at the start, every `--report-every-s`, and at the
end; the statuses each kind of call got; p50/p99 latency of the good calls; and any good
call that did not succeed (there should be none).
"""

from __future__ import annotations

import argparse
import random
import socket
import threading
import time
from collections import Counter, defaultdict

import grpc
import httpx
import msgpack
import numpy as np
import numpy.random  # noqa: F401  (np.random loads lazily, and its first use from several threads at once recurses)

from tadpole.benchmarks.hostile import SCORE, SCORE_VIDEO, ServerProcess, code_of
from tadpole.protos import reward_pb2, video_pb2

MIX = {
    "grpc-score": 40,
    "http-score": 20,
    "video-stream": 5,
    "grpc-garbage": 10,
    "grpc-invalid": 10,
    "http-bad-json": 5,
    "http-half-head": 5,
    "video-garbage": 5,
}
GOOD = {"grpc-score", "http-score", "video-stream"}


class Tally:
    """Statuses and good-call latencies from every client thread."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.statuses: dict[str, Counter[str]] = defaultdict(Counter)
        self.latency: dict[str, list[float]] = defaultdict(list)
        self.why: dict[str, list[str]] = defaultdict(list)
        """The first failures of each good kind: status and the server's (or client's) text."""

    def add(self, kind: str, status: str, seconds: float, detail: str = "") -> None:
        with self.lock:
            self.statuses[kind][status] += 1
            if kind in GOOD and status in ("OK", "200"):
                self.latency[kind].append(seconds)
            elif kind in GOOD and len(self.why[kind]) < 5:
                self.why[kind].append(f"{status} after {seconds:.2f} s: {detail}"[:300])

    def total(self) -> int:
        with self.lock:
            return sum(sum(c.values()) for c in self.statuses.values())


class Client:
    """One client thread's connections and calls."""

    def __init__(self, server: ServerProcess, seed: int):
        self.rng = random.Random(seed)
        self.server = server
        self.channel = grpc.insecure_channel(server.address)
        self.score = self.channel.unary_unary(
            SCORE,
            request_serializer=reward_pb2.ScoreRequest.SerializeToString,
            response_deserializer=reward_pb2.ScoreResponse.FromString,
        )
        self.raw_score = self.channel.unary_unary(
            SCORE, response_deserializer=reward_pb2.ScoreResponse.FromString
        )
        self.video = self.channel.stream_stream(
            SCORE_VIDEO,
            request_serializer=video_pb2.VideoRequest.SerializeToString,
            response_deserializer=video_pb2.VideoResponse.FromString,
        )
        self.raw_video = self.channel.stream_stream(
            SCORE_VIDEO, response_deserializer=video_pb2.VideoResponse.FromString
        )
        self.http = httpx.Client(base_url=f"http://127.0.0.1:{server.http_port}", timeout=30)
        frames = np.random.default_rng(seed).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
        self.frames = frames
        self.request = reward_pb2.ScoreRequest(
            prompt="a person standing", frames=frames.tobytes(), shape=[2, 64, 64, 3]
        )
        self.body = msgpack.packb(
            {"prompt": "a person standing", "frames": frames.tobytes(), "shape": [2, 64, 64, 3]},
            use_bin_type=True,
        )

    def close(self) -> None:
        self.http.close()
        self.channel.close()

    def call(self, kind: str) -> tuple[str, str]:
        """Make one call of `kind`; its status (a gRPC code name or an HTTP status) and, for
        a failure, what the server or the client library said."""
        try:
            return getattr(self, kind.replace("-", "_"))(), ""
        except grpc.RpcError as e:
            return code_of(e), str(e.details()) if hasattr(e, "details") else str(e)
        except (httpx.HTTPError, OSError) as e:
            return type(e).__name__, f"{e!r} (cause: {e.__cause__!r})"

    def grpc_score(self) -> str:
        self.score(self.request, timeout=30)
        return "OK"

    def http_score(self) -> str:
        r = self.http.post(
            "/v1/score", content=self.body, headers={"content-type": "application/msgpack"}
        )
        return str(r.status_code)

    def video_stream(self) -> str:
        start = video_pb2.VideoStart(prompt="a dog walking", window=2, stride=1, episode_length=4)
        messages = [video_pb2.VideoRequest(start=start)]
        for frame in np.concatenate([self.frames, self.frames]):
            shape = list(frame.shape)
            messages.append(
                video_pb2.VideoRequest(
                    frame=video_pb2.VideoFrame(frame=frame.tobytes(), shape=shape)
                )
            )
        messages.append(video_pb2.VideoRequest(end=video_pb2.VideoEnd()))
        responses = list(self.video(iter(messages), timeout=60))
        return "OK" if responses and responses[-1].done else "NOT_DONE"

    def grpc_garbage(self) -> str:
        self.raw_score(bytes([self.rng.randrange(256) for _ in range(8)]) + b"\xff", timeout=30)
        return "OK"

    def grpc_invalid(self) -> str:
        bad = reward_pb2.ScoreRequest(prompt="", frames=b"\x00" * 10, shape=[1, 2, 2, 3])
        self.score(bad, timeout=30)
        return "OK"

    def http_bad_json(self) -> str:
        r = self.http.post(
            "/v1/score",
            content=b'{"prompt": "x", "shape": [1,',
            headers={"content-type": "application/json"},
        )
        return str(r.status_code)

    def http_half_head(self) -> str:
        with socket.create_connection(("127.0.0.1", self.server.http_port), timeout=10) as s:
            s.sendall(b"POST /v1/score HTTP/1.1\r\nHost: soak\r\nContent-Le")
            time.sleep(self.rng.uniform(0.05, 0.3))  # then the client walks away
        return "abandoned"

    def video_garbage(self) -> str:
        list(self.raw_video(iter([b"\xff", b"\x0a\xff"]), timeout=30))
        return "OK"


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="tadpole bench soak", description=__doc__)
    p.add_argument("--duration-s", type=float, default=600.0, help="how long the traffic runs")
    p.add_argument("--clients", type=int, default=64, help="client threads")
    p.add_argument(
        "--report-every-s",
        type=float,
        default=30.0,
        help="seconds between progress lines (default: %(default)s)",
    )
    p.add_argument("--mock-latency-ms", type=float, default=5.0, help="mock model time per call")
    p.add_argument("--server-pythonpath", default=None, help="serve from this source tree")
    args = p.parse_args(argv)
    server = ServerProcess(
        ["--scorer", "mock", "--video-scorer", "mock", "--http-port", "0"]
        + ["--mock-latency-ms", str(args.mock_latency_ms)],  # image and video mocks
        args.server_pythonpath,
    )
    tally = Tally()
    kinds, weights = list(MIX), list(MIX.values())
    stop = threading.Event()

    def run(seed: int) -> None:
        client = Client(server, seed)
        try:
            while not stop.is_set():
                kind = client.rng.choices(kinds, weights)[0]
                started = time.monotonic()
                status, detail = client.call(kind)
                tally.add(kind, status, time.monotonic() - started, detail)
        finally:
            client.close()

    try:
        rss0, fds0 = server.rss_mb(), server.fds()
        print(
            f"soak: {args.clients} clients, {args.duration_s:g} s, mix {MIX}\n"
            f"  start: RSS {rss0:.0f} MB, {fds0} fds"
        )
        threads = [
            threading.Thread(target=run, args=(i,), daemon=True) for i in range(args.clients)
        ]
        started = time.monotonic()
        for t in threads:
            t.start()
        while (left := args.duration_s - (time.monotonic() - started)) > 0:
            time.sleep(min(left, args.report_every_s))
            print(
                f"  {time.monotonic() - started:5.0f} s: {tally.total()} calls, RSS "
                f"{server.rss_mb():.0f} MB, {server.fds()} fds",
                flush=True,
            )
        stop.set()
        for t in threads:
            t.join(120)
        time.sleep(2.0)  # let the server close what the clients left
        rss1, fds1 = server.rss_mb(), server.fds()
        took = time.monotonic() - started
        print(f"  end: RSS {rss1:.0f} MB ({rss1 - rss0:+.0f}), {fds1} fds ({fds1 - fds0:+d})")
        print(f"  {tally.total()} calls in {took:.0f} s ({tally.total() / took:.0f}/s); statuses:")
        failed_good = 0
        for kind in MIX:
            statuses = dict(tally.statuses[kind])
            print(f"    {kind:15s} {statuses}")
            if kind in GOOD:
                failed_good += sum(n for s, n in statuses.items() if s not in ("OK", "200"))
        for kind in sorted(tally.latency):
            lat = tally.latency[kind]
            print(
                f"  {kind} latency: p50 {percentile(lat, 50) * 1000:.1f} ms, p99 "
                f"{percentile(lat, 99) * 1000:.1f} ms ({len(lat)} calls)"
            )
        print(f"  good calls that failed: {failed_good}; server log lines: {server.log_lines}")
        for kind, why in sorted(tally.why.items()):
            for line in why:
                print(f"    {kind} failed: {line}")
        if server.tail:
            print(f"  last server log line: {server.tail[-1]}")
    finally:
        stop.set()
        server.kill()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
