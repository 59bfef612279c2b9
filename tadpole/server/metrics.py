"""Prometheus metrics of the reward server: one registry for every protocol shell.

`Metrics` is built by `tadpole serve` whatever the flags. Its recorders:

- HTTP `POST /v1/score` (`protocol="http"`) and `/v1/explain` (`"http-explain"`), gRPC `Score`
  (`"grpc"`) and `Explain` (`"grpc-explain"`): the unary gRPC methods through `observe_unary`,
- the video service: each `ScoreVideo` stream once it ends (`"grpc-video"`: its status, its
  length in seconds, the frames it received) and each `ScoreClip` (`"grpc-clip"`),
- the image batcher's model calls and queue depth.

They are exposed at `GET /metrics` of the HTTP app (`--http-port`) and, with `--metrics-port`,
by `serve_metrics` on a port of their own (the way to scrape a gRPC-only server). Light: only
prometheus_client, no torch, FastAPI or gRPC import.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
    start_http_server,
)

if TYPE_CHECKING:
    from wsgiref.simple_server import WSGIServer

    from tadpole.server.service import ScoringCore


R = TypeVar("R")


def observe_unary(
    metrics: RequestMetrics | None,
    protocol: str,
    context: Any,
    call: Callable[[], R],
    frames: Callable[[R], int],
) -> R:
    """Run a unary gRPC method's body and record it once: OK with `frames(response)`, else the
    code it aborted with (UNKNOWN for an exception that set none) and 0 frames."""
    started = time.perf_counter()
    try:
        response = call()
    except BaseException:
        if metrics is not None:
            code = context.code()
            name = "UNKNOWN" if code is None else code.name
            metrics.observe_request(protocol, name, time.perf_counter() - started, 0)
        raise
    if metrics is not None:
        metrics.observe_request(protocol, "OK", time.perf_counter() - started, frames(response))
    return response


class RequestMetrics(Protocol):
    """What the gRPC servicers report to (`Metrics` fits)."""

    def observe_request(self, protocol: str, status: str, seconds: float, frames: int) -> None: ...

    def observe_batch(self, requests: int, units: int, seconds: float) -> None: ...


class Metrics:
    """Prometheus metrics for every protocol shell, in a registry of their own (not the global).

    The HTTP app records its requests; the gRPC servicer can call `observe_request` too, and
    `observe_batch` fits `DynamicBatcher`'s `on_batch(n_items, units, seconds)` callback.
    """

    def __init__(self, registry: CollectorRegistry | None = None):
        self.registry = registry if registry is not None else CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "tadpole_requests",
            "Score requests by protocol and status code",
            ["protocol", "code"],
            registry=r,
        )
        self.latency = Histogram(
            "tadpole_request_seconds",
            "Score request latency, seconds",
            ["protocol"],
            buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30),
            registry=r,
        )
        self.frames = Counter(
            "tadpole_frames_scored", "Frames scored, by protocol", ["protocol"], registry=r
        )
        powers = tuple(float(2**i) for i in range(11))  # 1 .. 1024
        self.batch_units = Histogram(
            "tadpole_batch_units",
            "Noise draws (frames x noise_samples) per model call",
            buckets=powers,
            registry=r,
        )
        self.batch_requests = Histogram(
            "tadpole_batch_requests", "Requests per model call", buckets=powers, registry=r
        )
        self.batch_seconds = Histogram(
            "tadpole_batch_seconds", "Model time per batch, seconds", registry=r
        )
        self.queue_depth = Gauge(
            "tadpole_queue_depth", "Requests waiting in the batcher's queue", registry=r
        )

    def observe_request(self, protocol: str, status: str, seconds: float, frames: int) -> None:
        """One finished score request; `frames` is the number scored (0 when it failed)."""
        self.requests.labels(protocol, status).inc()
        self.latency.labels(protocol).observe(seconds)
        if frames:
            self.frames.labels(protocol).inc(frames)

    def observe_batch(self, requests: int, units: int, seconds: float) -> None:
        """One model call of the batcher (`DynamicBatcher.on_batch`)."""
        self.batch_requests.observe(requests)
        self.batch_units.observe(units)
        self.batch_seconds.observe(seconds)

    def track_queue_depth(self, depth: Callable[[], float]) -> None:
        """Read the queue-depth gauge from `depth()` at every scrape."""
        self.queue_depth.set_function(depth)

    def attach(self, core: ScoringCore) -> None:
        """Record `core`'s batches, unless its batcher already reports to someone else."""
        if core.batcher.on_batch is None:
            core.batcher.on_batch = self.observe_batch

    def render(self) -> bytes:
        """The registry in Prometheus text format."""
        return generate_latest(self.registry)


class MetricsServer:
    """`/metrics` on a port of its own (prometheus_client's server, in a daemon thread)."""

    def __init__(
        self,
        metrics: Metrics,
        host: str,
        port: int,
        *,
        tls_cert: str | None = None,
        tls_key: str | None = None,
    ):
        self._metrics, self.host, self._port = metrics, host, port
        self._tls = (tls_cert, tls_key)
        self._server: WSGIServer | None = None
        self.scheme = "https" if tls_cert is not None else "http"

    def start(self) -> int:
        """Listen; returns the bound port (OSError if it cannot be bound)."""
        cert, key = self._tls
        server, _ = start_http_server(
            self._port,
            addr=self.host.strip("[]"),
            registry=self._metrics.registry,
            certfile=cert,
            keyfile=key,
        )
        self._server = server
        return int(server.server_port)

    @property
    def url(self) -> str:
        assert self._server is not None, "not started"
        host = f"[{self.host.strip('[]')}]" if ":" in self.host else self.host
        return f"{self.scheme}://{host}:{self._server.server_port}/metrics"

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
