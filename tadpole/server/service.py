"""The gRPC reward server: a thin shell around a scorer and the dynamic batcher.

The servicer decodes and validates (`tadpole.server.requests`), submits to the batcher and
encodes; bad input gets INVALID_ARGUMENT with a one-line reason, never a traceback. The server
listens before the model is loaded; `grpc.health.v1` says SERVING only once it is loaded and
warmed up. Server reflection is on. An optional shared token guards RewardService and TLS
is optional (`tadpole.server.auth`); health and reflection stay open.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent import futures
from typing import Protocol

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

import tadpole
from tadpole.common.serve_config import ServeConfig
from tadpole.protos import reward_pb2, reward_pb2_grpc
from tadpole.server.auth import TokenInterceptor, server_credentials
from tadpole.server.batcher import DeadlineExpired, DynamicBatcher, QueueFull
from tadpole.server.requests import InvalidRequest, parse_score_request
from tadpole.server.scorer import FrameTerms, ScoreJob, Scorer
from tadpole.server.video_service import (
    VIDEO_SERVICE_NAME,
    VideoCore,
    add_video_service,
    build_video_scorer,
)

log = logging.getLogger("tadpole.server")


class RequestMetrics(Protocol):
    """What the servers report to (tadpole.server.http.Metrics fits)."""

    def observe_request(self, protocol: str, status: str, seconds: float, frames: int) -> None: ...

    def observe_batch(self, requests: int, units: int, seconds: float) -> None: ...


SERVICE_NAME = reward_pb2.DESCRIPTOR.services_by_name["RewardService"].full_name

NO_DEADLINE_S = 1e8
"""gRPC reports a call without a deadline as ~infinite time left; beyond this means none."""


def build_scorer(config: ServeConfig) -> Scorer:
    """The scorer a config names (imports torch-heavy code only when needed)."""
    if config.scorer == "mock":
        from tadpole.server.mock import MockScorer

        return MockScorer(latency_s=config.mock_latency_ms / 1000.0)
    from tadpole.server.diffusion import DiffusionScorer

    return DiffusionScorer(config.model, device=config.device, dtype=config.dtype)


class ScoringCore:
    """The scorer behind the batcher: what every protocol shell submits to."""

    def __init__(
        self,
        scorer: Scorer,
        config: ServeConfig,
        *,
        on_batch: Callable[[int, int, float], None] | None = None,
    ):
        self.scorer = scorer
        self.config = config
        self.batcher: DynamicBatcher[ScoreJob, FrameTerms] = DynamicBatcher(
            scorer.score,
            max_batch=config.max_batch,
            max_delay_s=config.max_delay_ms / 1000.0,
            max_queue=config.max_queue,
            idle_s=None if config.idle_ms is None else config.idle_ms / 1000.0,
            settle_s=None if config.settle_ms is None else config.settle_ms / 1000.0,
            name="tadpole-batcher",
            on_batch=on_batch,
        )

    def parse(self, **values) -> ScoreJob:
        """Validate plain request values against this server's limits and defaults."""
        return parse_score_request(
            **values,
            limits=self.config.limits,
            defaults=self.config.defaults,
            num_train_timesteps=self.scorer.info.num_train_timesteps,
        )

    def submit(self, job: ScoreJob, deadline: float | None) -> futures.Future[FrameTerms]:
        """Queue a job; raises QueueFull."""
        return self.batcher.submit(job, size=job.n * job.noise_samples, deadline=deadline)

    def warmup(self) -> None:
        """Score one dummy frame so the first real request pays no start-up cost."""
        frame = np.zeros((1, 64, 64, 3), np.uint8)
        self.scorer.score([ScoreJob(frame, "warm-up", np.zeros(1, np.uint64))])

    def info(self) -> reward_pb2.Info:
        s, c = self.scorer.info, self.config
        return reward_pb2.Info(
            version=tadpole.__version__,
            scorer=s.kind,
            model=s.model,
            dtype=s.dtype,
            device=s.device,
            resolution=s.resolution,
            prediction_type=s.prediction_type,
            num_train_timesteps=s.num_train_timesteps,
            w_align=c.w_align,
            w_rec=c.w_rec,
            noise_range=reward_pb2.NoiseRange(low=c.noise_range[0], high=c.noise_range[1]),
            noise_samples=c.noise_samples,
            variant=c.variant,
            negative_prompt=c.negative_prompt or "",
            limits=reward_pb2.Limits(
                max_batch=c.max_batch,
                max_request_frames=c.max_request_frames,
                max_frame_side=c.max_frame_side,
                max_prompt_chars=c.limits.max_prompt_chars,
                max_noise_samples=c.limits.max_noise_samples,
                max_message_bytes=c.max_message_bytes,
                max_queue=c.max_queue,
                max_delay_ms=c.max_delay_ms,
            ),
        )

    def close(self) -> None:
        self.batcher.close()


class RewardServicer(reward_pb2_grpc.RewardServiceServicer):
    """gRPC shell: decode, validate, submit, encode."""

    def __init__(self, ready: Callable[[], ScoringCore | None], metrics: RequestMetrics | None):
        self._ready = ready
        self._metrics = metrics

    def _core(self, context: grpc.ServicerContext) -> ScoringCore:
        core = self._ready()
        if core is None:
            context.abort(grpc.StatusCode.UNAVAILABLE, "the model is still loading; retry")
        assert core is not None
        return core

    def Score(self, request: reward_pb2.ScoreRequest, context: grpc.ServicerContext):
        started = time.perf_counter()
        try:
            response = self._score(request, context)
        except BaseException:
            self._observe(context.code() or grpc.StatusCode.UNKNOWN, started, 0)
            raise
        self._observe(grpc.StatusCode.OK, started, len(response.rewards))
        return response

    def _observe(self, code: grpc.StatusCode, started: float, frames: int) -> None:
        if self._metrics is not None:
            self._metrics.observe_request("grpc", code.name, time.perf_counter() - started, frames)

    def _score(self, request: reward_pb2.ScoreRequest, context: grpc.ServicerContext):
        core = self._core(context)
        try:
            job = core.parse(
                prompt=request.prompt,
                frames=request.frames,
                shape=list(request.shape),
                seeds=list(request.seeds),
                noise_range=(
                    (request.noise_range.low, request.noise_range.high)
                    if request.HasField("noise_range")
                    else None
                ),
                w_align=request.w_align if request.HasField("w_align") else None,
                w_rec=request.w_rec if request.HasField("w_rec") else None,
                noise_samples=request.noise_samples,
                variant=request.variant,
                negative_prompt=request.negative_prompt,
            )
        except InvalidRequest as e:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(e))
        remaining = context.time_remaining()
        if remaining is not None and remaining > NO_DEADLINE_S:  # no deadline: ~infinite
            remaining = None
        deadline = None if remaining is None else time.monotonic() + remaining
        try:
            future = core.submit(job, deadline)
        except QueueFull as e:
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, f"{e}; retry with backoff")
        context.add_callback(future.cancel)  # client gone: drop the work if not started
        try:
            terms = future.result(timeout=remaining)
        except (DeadlineExpired, futures.TimeoutError):
            context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, "deadline passed before scoring")
        except futures.CancelledError:
            context.abort(grpc.StatusCode.CANCELLED, "cancelled")
        except Exception as e:
            log.exception("scoring failed")
            context.abort(grpc.StatusCode.INTERNAL, f"scoring failed: {type(e).__name__}")
        return reward_pb2.ScoreResponse(
            rewards=terms.reward.tolist(),
            align=terms.align.tolist(),
            rec=terms.rec.tolist(),
            seeds=job.seeds.tolist(),
            timesteps=terms.timesteps.tolist(),
            rec_negative=[] if terms.rec_negative is None else terms.rec_negative.tolist(),
        )

    def GetInfo(self, request: reward_pb2.GetInfoRequest, context: grpc.ServicerContext):
        return self._core(context).info()


class RewardServer:
    """A gRPC server that listens at once and loads its scorer in the background.

    Health is NOT_SERVING until the scorer is loaded and warmed up, then SERVING.
    """

    def __init__(
        self,
        config: ServeConfig,
        scorer_factory: Callable[[], Scorer] | None = None,
        *,
        metrics: RequestMetrics | None = None,
    ):
        self.config = config
        self.metrics = metrics
        self._factory = scorer_factory or (lambda: build_scorer(config))
        self.core: ScoringCore | None = None
        self.load_error: BaseException | None = None
        self._loaded = threading.Event()
        self.health = health.HealthServicer()
        self._credentials = server_credentials(config.tls_cert, config.tls_key)
        opts = [
            ("grpc.max_receive_message_length", config.max_message_bytes),
            ("grpc.max_send_message_length", config.max_message_bytes),
            ("grpc.so_reuseport", 0),
        ]
        self.grpc = grpc.server(
            futures.ThreadPoolExecutor(config.threads, thread_name_prefix="tadpole-rpc"),
            options=opts,
            interceptors=self._interceptors(),
        )
        reward_pb2_grpc.add_RewardServiceServicer_to_server(
            RewardServicer(lambda: self.core, metrics), self.grpc
        )
        self.video_core: VideoCore | None = None
        add_video_service(self.grpc, lambda: self.video_core)
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.grpc)
        self._set_health(health_pb2.HealthCheckResponse.NOT_SERVING)
        self.health.set(VIDEO_SERVICE_NAME, health_pb2.HealthCheckResponse.NOT_SERVING)
        try:
            from grpc_reflection.v1alpha import reflection

            names = (SERVICE_NAME, VIDEO_SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME)
            reflection.enable_server_reflection(names, self.grpc)
        except ImportError:  # reflection is part of the server extra; optional here
            pass
        self.port = 0

    def _interceptors(self) -> list[grpc.ServerInterceptor]:
        """The token check on RewardService when a token is set (health, reflection: open)."""
        if self.config.token is None:
            return []

        def rejected(method: str) -> None:
            if self.metrics is not None and method.endswith("/Score"):
                self.metrics.observe_request("grpc", "UNAUTHENTICATED", 0.0, 0)

        return [
            TokenInterceptor(
                self.config.token, {SERVICE_NAME, VIDEO_SERVICE_NAME}, on_reject=rejected
            )
        ]

    def _set_health(self, status) -> None:
        self.health.set("", status)
        self.health.set(SERVICE_NAME, status)

    def start(self) -> int:
        """Listen, then load the scorer in the background. Returns the bound port."""
        address = f"{self.config.host}:{self.config.port}"
        if self._credentials is None:
            self.port = self.grpc.add_insecure_port(address)
        else:
            self.port = self.grpc.add_secure_port(address, self._credentials)
        if self.port == 0:
            raise OSError(f"could not listen on {address}")
        self.grpc.start()
        threading.Thread(target=self._load, name="tadpole-load", daemon=True).start()
        return self.port

    def _load(self) -> None:
        try:
            on_batch = None if self.metrics is None else self.metrics.observe_batch
            core = ScoringCore(self._factory(), self.config, on_batch=on_batch)
            if self.config.warmup:
                core.warmup()
            self.core = core
            if self.config.video_scorer != "off":
                c = self.config
                video = VideoCore(build_video_scorer(c, c.device, c.dtype), c, c.limits)
                if c.warmup:
                    video.warmup()
                self.video_core = video
                self.health.set(VIDEO_SERVICE_NAME, health_pb2.HealthCheckResponse.SERVING)
            self._set_health(health_pb2.HealthCheckResponse.SERVING)
        except BaseException as e:  # reported by wait_ready / the serve command
            self.load_error = e  # printed once, by whoever waits (not logged here too)
            log.debug("loading the scorer failed: %s", e, exc_info=True)
        finally:
            self._loaded.set()

    def wait_ready(self, timeout: float | None = None) -> ScoringCore:
        """Block until loaded; re-raise a load failure."""
        if not self._loaded.wait(timeout):
            raise TimeoutError(f"scorer not loaded within {timeout} s")
        if self.load_error is not None:
            raise self.load_error
        assert self.core is not None
        return self.core

    def stop(self, grace: float | None = 1.0) -> None:
        """Stop serving: NOT_SERVING, finish in-flight RPCs within `grace`, close the batcher."""
        self.health.enter_graceful_shutdown()
        self.grpc.stop(grace).wait()
        if self.core is not None:
            self.core.close()
        if self.video_core is not None:
            self.video_core.close_all()
