"""The gRPC reward server: a thin shell around a scorer and the dynamic batcher.

The servicer decodes and validates (`tadpole.server.requests`), submits to the batcher and
encodes; bad input gets INVALID_ARGUMENT with a one-line reason, never a traceback. The server
listens before the model is loaded; `grpc.health.v1` says SERVING only once it is loaded and
warmed up. Server reflection is on. An optional shared token guards RewardService and TLS
is optional (`tadpole.common.auth`); health and reflection stay open. The server itself, its
interceptors, pools, bind policy and stop bound, is `tadpole.common.grpc_server.GrpcServer`,
as for every gRPC service the project starts.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from concurrent import futures
from pathlib import Path

import grpc
import numpy as np

import tadpole
from tadpole.common.batcher import DynamicBatcher, grpc_caller
from tadpole.common.grpc_server import STOP_BOUND_S, GrpcServer
from tadpole.common.serve_config import ServeConfig, batch_invariant_setting
from tadpole.common.status import NotReady, Overloaded, abort, deadline_of, time_left
from tadpole.common.transport import Admission
from tadpole.protos import reward_pb2, reward_pb2_grpc
from tadpole.server.metrics import RequestMetrics, observe_unary
from tadpole.server.requests import InvalidRequest, parse_score_request, reward_values
from tadpole.server.scorer import FrameTerms, ScoreJob, Scorer
from tadpole.server.video_core import VideoCore, build_video_scorer
from tadpole.server.video_service import SCORE_VIDEO_METHOD, VIDEO_SERVICE_NAME, add_video_service

log = logging.getLogger("tadpole.server")

SERVICE_NAME = reward_pb2.DESCRIPTOR.services_by_name["RewardService"].full_name

_SCORING_PROTOCOLS = {"Score": "grpc", "ScoreVideo": "grpc-video", "ScoreClip": "grpc-clip"}
"""The scoring methods, by name, and the `protocol` label their metrics carry."""

QUICK_METHODS = (f"/{SERVICE_NAME}/GetInfo",)
"""Calls of the reserve pool beside health Check (`tadpole.common.grpc_server`)."""


def build_scorer(config: ServeConfig) -> Scorer:
    """The scorer a config names (imports torch-heavy code only when needed)."""
    if config.scorer == "mock":
        from tadpole.server.mock import MockScorer

        return MockScorer(latency_s=config.mock_latency_ms / 1000.0)
    if config.scorer == "clip":
        from tadpole.server.clip import ClipScorer

        return ClipScorer(
            config.clip_model,
            baseline=config.clip_baseline,
            alpha=config.clip_alpha,
            device=config.device,
            dtype=config.dtype,
            batch_invariant=batch_invariant_setting(config.batch_invariant),
        )
    from tadpole.server.diffusion import DiffusionScorer

    return DiffusionScorer(
        config.model,
        device=config.device,
        dtype=config.dtype,
        weights_variant=config.weights_variant,
        batch_invariant=batch_invariant_setting(config.batch_invariant),
    )


def public_model_id(model: str) -> str:
    """What GetInfo and /v1/info show of a model: a Hub id as is, a local folder by its name.

    A host's absolute paths stay private (they tell a caller about the server's filesystem).
    """
    path = Path(model)
    if path.is_absolute() or model.startswith((".", "~")) or path.exists():
        return path.name or model
    return model


def server_admission(config: ServeConfig) -> Admission:
    """The call and byte bounds a config sets (threads - reserve_threads scoring calls)."""
    return Admission(
        max_calls=max(1, config.threads - config.reserve_threads),
        max_bytes=max(config.max_message_bytes, int(config.max_inflight_mb * 1024 * 1024)),
    )


def join_terms(parts: list[FrameTerms]) -> FrameTerms:
    """The terms of a job's parts, concatenated in order."""

    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(p, name) for p in parts])

    negative = None if parts[0].rec_negative is None else cat("rec_negative")
    return FrameTerms(
        reward=cat("reward"),
        align=cat("align"),
        rec=cat("rec"),
        timesteps=cat("timesteps"),
        rec_negative=negative,
    )


class ScoringCore:
    """The scorer behind the batcher: what every protocol shell submits to."""

    def __init__(
        self,
        scorer: Scorer,
        config: ServeConfig,
        *,
        on_batch: Callable[[int, int, float], None] | None = None,
        admission: Admission | None = None,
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
        self.admission = admission or server_admission(config)
        """Calls and request bytes in flight, shared by every protocol shell."""

    def parse(self, **values) -> ScoreJob:
        """Validate plain request values against this server's limits and defaults."""
        job = parse_score_request(
            **values,
            limits=self.config.limits,
            defaults=self.config.defaults,
            num_train_timesteps=self.scorer.info.num_train_timesteps,
        )
        if job.noise_samples > self.config.max_batch:
            raise InvalidRequest(
                f"noise_samples {job.noise_samples} is more than this server's max_batch of "
                f"{self.config.max_batch} draws per model call"
            )
        check_prompt = getattr(self.scorer, "check_prompt", None)  # text-encoder scorers
        if check_prompt is not None:
            for prompt in (job.prompt, job.negative_prompt):
                try:
                    if prompt:
                        check_prompt(prompt)
                except ValueError as e:  # too many tokens: refused, never cut
                    raise InvalidRequest(str(e)) from None
        return job

    def submit(
        self, job: ScoreJob, deadline: float | None, caller: str | None = None
    ) -> futures.Future[FrameTerms]:
        """Queue a job, cut into model calls of at most max_batch draws; raises QueueFull.

        The parts of a large job are queued one after another, so other requests are computed
        between them (`DynamicBatcher.submit_parts`).
        """
        per_part = max(1, self.config.max_batch // job.noise_samples)  # frames per model call
        parts = job.split(per_part)
        sizes = [p.n * p.noise_samples for p in parts]
        return self.batcher.submit_parts(parts, sizes, join_terms, deadline, caller)

    def warmup(self) -> None:
        """Score one dummy frame so the first real request pays no start-up cost."""
        frame = np.zeros((1, 64, 64, 3), np.uint8)
        self.scorer.score([ScoreJob(frame, "warm-up", np.zeros(1, np.uint64))])

    def info(self) -> reward_pb2.Info:
        s, c = self.scorer.info, self.config
        return reward_pb2.Info(
            version=tadpole.__version__,
            scorer=s.kind,
            model=public_model_id(s.model),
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

    def close(self, timeout: float | None = 5.0) -> None:
        self.batcher.close(timeout)


class RewardServicer(reward_pb2_grpc.RewardServiceServicer):
    """gRPC shell: decode, validate, submit, encode."""

    def __init__(
        self,
        ready: Callable[[], ScoringCore | None],
        metrics: RequestMetrics | None,
        admission: Admission,
    ):
        self._ready = ready
        self._metrics = metrics
        self._admission = admission

    def _core(self, context: grpc.ServicerContext) -> ScoringCore:
        core = self._ready()
        if core is None:
            abort(context, NotReady("the model is still loading"))
        assert core is not None
        return core

    def Score(self, request: reward_pb2.ScoreRequest, context: grpc.ServicerContext):
        def admitted() -> reward_pb2.ScoreResponse:
            admission, nbytes = self._admission, len(request.frames)
            refused = admission.try_bytes(nbytes)  # its call slot: taken by the server's pools
            if refused is not None:
                abort(context, Overloaded(refused))
            try:
                return self._score(request, context)
            finally:
                admission.release_bytes(nbytes)

        return observe_unary(self._metrics, "grpc", context, admitted, lambda r: len(r.rewards))

    def _score(self, request: reward_pb2.ScoreRequest, context: grpc.ServicerContext):
        core = self._core(context)
        try:
            job = core.parse(
                prompt=request.prompt,
                frames=request.frames,
                shape=list(request.shape),
                seeds=list(request.seeds),
                timestep_seeds=list(request.timestep_seeds),
                **reward_values(request),  # RewardParams, or the older fields 5 to 10
            )
        except InvalidRequest as e:
            abort(context, e)
        deadline = deadline_of(context)
        try:
            future = core.submit(job, deadline, grpc_caller(context))
        except Exception as e:  # QueueFull, BatcherClosed: the status table says which status
            abort(context, e)
        context.add_callback(future.cancel)  # client gone: drop the work if not started
        try:
            terms = future.result(timeout=time_left(deadline))
        except Exception as e:
            abort(context, e)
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

    def Explain(self, request: reward_pb2.ExplainRequest, context: grpc.ServicerContext):
        from tadpole.server.explain import grpc_explain

        def explained() -> reward_pb2.ExplainResponse:
            return grpc_explain(self._core(context), request, context, self._admission)

        def frames(response: reward_pb2.ExplainResponse) -> int:
            return request.shape[0] if len(request.shape) else 0  # valid once it was answered

        return observe_unary(self._metrics, "grpc-explain", context, explained, frames)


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
        if not 0 <= config.reserve_threads < config.threads:
            raise ValueError(
                f"reserve_threads must be in [0, threads={config.threads}), "
                f"got {config.reserve_threads}"
            )
        self.admission = server_admission(config)
        self.server = GrpcServer(
            host=config.host,
            port=config.port,
            guarded=(SERVICE_NAME, VIDEO_SERVICE_NAME),
            work=self.admission.work,
            quick=max(1, config.reserve_threads),
            token=config.token,
            allow_open=config.insecure_no_token,
            tls_cert=config.tls_cert,
            tls_key=config.tls_key,
            max_message_bytes=config.max_message_bytes,
            quick_methods=QUICK_METHODS,
            sentinel_streams=(SCORE_VIDEO_METHOD,),
            on_refused=self._refused,
        )
        self.grpc = self.server.grpc
        self.health = self.server.health
        reward_pb2_grpc.add_RewardServiceServicer_to_server(
            RewardServicer(lambda: self.core, metrics, self.admission), self.grpc
        )
        self.video_core: VideoCore | None = None
        add_video_service(
            self.grpc, lambda: self.video_core, admission=self.admission, metrics=metrics
        )
        self.server.set_health(False)
        self.server.enable_reflection()
        self.port = 0

    def _refused(self, method: str, code: str) -> None:
        """A call refused before its servicer ran (token, pools): counted in the metrics."""
        protocol = _SCORING_PROTOCOLS.get(method.rsplit("/", 1)[-1])
        if self.metrics is not None and protocol is not None:
            self.metrics.observe_request(protocol, code, 0.0, 0)

    def _set_health(self, serving: bool) -> None:
        self.server.set_health(serving, (SERVICE_NAME,))

    def start(self) -> int:
        """Listen, then load the scorer in the background. Returns the bound port."""
        self.port = self.server.start()
        threading.Thread(target=self._load, name="tadpole-load", daemon=True).start()
        return self.port

    def _load(self) -> None:
        try:
            on_batch = None if self.metrics is None else self.metrics.observe_batch
            core = ScoringCore(
                self._factory(), self.config, on_batch=on_batch, admission=self.admission
            )
            if self.config.warmup:
                core.warmup()
            self.core = core
            if self.config.video_scorer != "off":
                c = self.config
                video = VideoCore(build_video_scorer(c, c.device, c.dtype), c, c.limits)
                if c.warmup:
                    video.warmup()
                self.video_core = video
                self.server.set_health(True, (VIDEO_SERVICE_NAME,))
            self._set_health(True)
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

    def stop(self, grace: float | None = 1.0, *, bound_s: float = STOP_BOUND_S) -> bool:
        """Stop serving: NOT_SERVING, let in-flight RPCs finish within `grace`, close the batchers.

        Returns within grace + bound_s whatever clients did (`GrpcServer.stop`): True if
        grpcio confirmed the stop, False if not (then leave with os._exit, as serve does).
        """

        def end_streams() -> None:  # fails what streams wait on, so their handlers return
            if self.video_core is not None:
                self.video_core.close_all()

        def end_work() -> None:  # calls still open past the grace: their handlers return now
            if self.core is not None:
                self.core.close(timeout=0.0)

        clean = self.server.stop(grace, bound_s=bound_s, then=end_streams, after_grace=end_work)
        if self.core is not None:
            self.core.close(timeout=0.0)
        return clean
