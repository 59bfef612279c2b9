"""The streaming video reward service: sessions of sliding windows over gRPC.

A `ScoreVideo` stream is one episode. The actor sends a start message, then each frame once,
then an end message. The server encodes each frame once (VAE, batched across sessions), keeps
the session's last n latents, scores a window every `stride` frames (UNet, batched across
sessions), and answers every frame with the steps whose rewards just became final
(`SlidingWindowReward`). The end message forces the last window and finishes every step.

Sessions are bounded in number (RESOURCE_EXHAUSTED beyond) and in idle time
(DEADLINE_EXCEEDED once no message came for that long); a broken or cancelled stream frees
its session at once. Bad input gets INVALID_ARGUMENT with a one-line reason and ends only its
own stream. `ScoreClip` scores a recorded episode in one call with the same seeds, so a clip
and a stream of the same frames and seed give the same rewards.

The servicer is attached to any grpc.server with `add_video_service(server, ready)`.
"""

from __future__ import annotations

import logging
import queue
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent import futures
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import grpc
import numpy as np
import torch

from tadpole.common.batcher import DynamicBatcher
from tadpole.common.seeds import VIDEO_NOISE_LEVELS, latent_seed, window_seed, window_timestep_seed
from tadpole.common.serve_config import ServeConfig, batch_invariant_setting
from tadpole.common.status import (
    Expired,
    InvalidRequest,
    NotReady,
    Overloaded,
    SessionLimit,
    ShuttingDown,
    abort,
    deadline_of,
)
from tadpole.common.transport import Admission, is_unparseable, unparseable_reason
from tadpole.common.wire import WireError, decode_frames
from tadpole.protos import reward_pb2, video_pb2, video_pb2_grpc
from tadpole.server.metrics import RequestMetrics
from tadpole.server.requests import (
    Defaults,
    Limits,
    check_prompt,
    parse_reward_params,
    reward_values,
)
from tadpole.server.reward import DEFAULT_VARIANT, RewardVariant
from tadpole.server.scorer import FrameTerms, ScoreJob, ScorerInfo
from tadpole.server.video import (
    ClipScore,
    EncodeJob,
    VideoScorer,
    WindowJob,
    score_episode,
)
from tadpole.server.windows import ALIGNMENTS, Alignment, SlidingWindowReward, Window

log = logging.getLogger("tadpole.server.video")

VIDEO_SERVICE_NAME = video_pb2.DESCRIPTOR.services_by_name["VideoRewardService"].full_name


def build_video_scorer(
    config: ServeConfig, device: str = "auto", dtype: str = "auto"
) -> VideoScorer:
    """The video scorer a config names (imports torch-heavy code only when needed)."""
    if config.video_scorer == "mock":
        from tadpole.server.video import MockVideoScorer

        return MockVideoScorer(latency_s=config.mock_latency_ms / 1000.0)
    if config.video_scorer == "off":
        raise ValueError("the video scorer is off")
    from tadpole.server.video import VideoDiffusionScorer

    return VideoDiffusionScorer(
        config.video_model,
        motion_adapter=config.video_motion_adapter,
        device=device,
        dtype=dtype,  # type: ignore[arg-type]
        uncond_prompt=config.video_uncond_prompt,
        batch_invariant=batch_invariant_setting(config.batch_invariant),
    )


# -- sessions ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class SessionParams:
    """A validated start message."""

    prompt: str
    n: int
    stride: int
    seed: int
    episode_length: int | None
    """Steps, when known."""
    noise_range: tuple[int, int]
    w_align: float
    w_rec: float
    noise_samples: int = 1
    variant: RewardVariant = DEFAULT_VARIANT
    negative_prompt: str | None = None
    normalization: str = "symlog"
    """The pointwise f of each weighted term: symlog, direct or symexp."""
    alignment: Alignment = "step"
    """Which frame is which step (`tadpole.server.windows`); "step" when a start names none."""
    noise_level: str = "episode"
    """One t for every window (the authors' draw) or "window" (one per window)."""

    @property
    def reward(self) -> dict[str, Any]:
        """The reward parameters, as ScoreJob's keyword arguments."""
        return {
            "noise_range": self.noise_range,
            "w_align": self.w_align,
            "w_rec": self.w_rec,
            "noise_samples": self.noise_samples,
            "variant": self.variant,
            "negative_prompt": self.negative_prompt,
            "normalization": self.normalization,
        }


@dataclass
class VideoSession:
    """One episode's state: its aggregator, its last n latents and its frame size."""

    id: int
    params: SessionParams
    agg: SlidingWindowReward
    latents: deque[torch.Tensor]
    last_active: float
    cancel: Callable[[], object] | None = None
    frame_shape: tuple[int, ...] | None = None


class SessionStore:
    """Live sessions, bounded in number; sessions idle too long are reaped to make room."""

    def __init__(
        self,
        max_sessions: int,
        idle_timeout_s: float,
        clock: Callable[[], float] = time.monotonic,
    ):
        if max_sessions < 1 or idle_timeout_s <= 0:
            raise ValueError("max_sessions must be >= 1 and idle_timeout_s > 0")
        self.max_sessions = max_sessions
        self.idle_timeout_s = idle_timeout_s
        self.clock = clock
        self.opened = 0
        self.expired = 0
        self._sessions: dict[int, VideoSession] = {}
        self._lock = threading.Lock()
        self._next_id = 0

    def __len__(self) -> int:
        return len(self._sessions)

    def open(
        self, params: SessionParams, cancel: Callable[[], object] | None = None
    ) -> VideoSession:
        """A new session; raises SessionLimit when every slot is taken by a live session."""
        self.reap()
        with self._lock:
            if len(self._sessions) >= self.max_sessions:
                raise SessionLimit(
                    f"{len(self._sessions)} video sessions are open; the limit is "
                    f"{self.max_sessions}"
                )
            self._next_id += 1
            session = VideoSession(
                id=self._next_id,
                params=params,
                agg=SlidingWindowReward(
                    params.n,
                    params.stride,
                    params.episode_length,
                    w_align=params.w_align,
                    w_rec=params.w_rec,
                    variant=params.variant,
                    alignment=params.alignment,
                    normalization=params.normalization,
                ),
                latents=deque(maxlen=params.n),
                last_active=self.clock(),
                cancel=cancel,
            )
            self._sessions[session.id] = session
            self.opened += 1
            return session

    def touch(self, session: VideoSession) -> None:
        """Mark a session active now."""
        session.last_active = self.clock()

    def close(self, session: VideoSession) -> bool:
        """Free a session (idempotent); True if it was open."""
        with self._lock:
            return self._sessions.pop(session.id, None) is not None

    def reap(self) -> list[VideoSession]:
        """Free (and cancel) every session idle for longer than the timeout."""
        now = self.clock()
        with self._lock:
            idle = [s for s in self._sessions.values() if now - s.last_active > self.idle_timeout_s]
            for s in idle:
                del self._sessions[s.id]
            self.expired += len(idle)
        for s in idle:
            if s.cancel is not None:
                s.cancel()
        return idle


# -- the core ----------------------------------------------------------------------------------


@dataclass
class VideoStats:
    """Counters, read by benchmarks and logs; `add` is thread-safe."""

    frames_received: int = 0
    """Frames that arrived over the wire (streams and clips)."""
    frames_encoded: int = 0
    """Frames through the VAE."""
    windows_scored: int = 0
    """Windows through the UNet."""
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def add(self, name: Literal["frames_received", "frames_encoded", "windows_scored"], k: int):
        with self._lock:
            setattr(self, name, getattr(self, name) + k)


class _BatchedScorer:
    """A VideoScorer whose calls go through the core's batchers (shared by all sessions)."""

    def __init__(self, core: VideoCore, deadline: float | None):
        self.core = core
        self.deadline = deadline
        self.info = core.scorer.info
        self.latent_shape = core.scorer.latent_shape
        self.max_window = core.scorer.max_window

    def _wait(self, future: futures.Future):
        remaining = None if self.deadline is None else self.deadline - time.monotonic()
        return future.result(timeout=remaining)

    def encode(self, jobs: Sequence[EncodeJob]) -> list[torch.Tensor]:
        encoder = self.core.encoder
        pending = [encoder.submit(j, size=len(j.seeds), deadline=self.deadline) for j in jobs]
        out = [self._wait(f) for f in pending]
        self.core.stats.add("frames_encoded", sum(len(j.seeds) for j in jobs))
        return out

    def score(self, jobs: Sequence[ScoreJob]) -> list[FrameTerms]:
        pending = [self.core.windows.submit(j, size=j.n, deadline=self.deadline) for j in jobs]
        out = [self._wait(f) for f in pending]
        self.core.stats.add("windows_scored", len(jobs))
        return out


class VideoCore:
    """The video scorer behind two batchers (VAE, UNet) and the session store."""

    def __init__(self, scorer: VideoScorer, config: ServeConfig, limits: Limits | None = None):
        self.scorer = scorer
        self.config = config
        self.limits = limits or Limits()
        self.max_window = min(config.video_max_window, scorer.max_window)
        self.sessions = SessionStore(config.video_max_sessions, config.video_idle_timeout_s)
        self.stats = VideoStats()
        self.closing = threading.Event()
        """Set by close_all: open streams end (UNAVAILABLE) instead of waiting for clients."""
        delay = config.max_delay_ms / 1000.0
        queue_size = 4 * config.video_max_sessions + 64  # a session waits on one job at a time
        self.encoder: DynamicBatcher[EncodeJob, torch.Tensor] = DynamicBatcher(
            scorer.encode,
            max_batch=config.video_encode_batch,
            max_delay_s=delay,
            max_queue=queue_size,
            name="tadpole-video-vae",
        )
        self.windows: DynamicBatcher[ScoreJob, FrameTerms] = DynamicBatcher(
            scorer.score,
            max_batch=config.video_max_batch_frames,
            max_delay_s=delay,
            max_queue=queue_size,
            name="tadpole-video-unet",
        )

    @property
    def info(self) -> ScorerInfo:
        return self.scorer.info

    def parse_params(
        self,
        *,
        prompt: str,
        window: int,
        stride: int,
        seed: int | None,
        episode_length: int,
        alignment: str | None = None,
        noise_level: str | None = None,
        **values: Any,
    ) -> SessionParams:
        """Plain start values -> SessionParams, or InvalidRequest saying why not.

        `values` are the reward parameters (`reward_values` of the message), validated as for
        images by `parse_reward_params`, against the video defaults; `alignment` None or ""
        is "step" (what older clients send); `noise_level` None or "" is "episode".
        """
        check_prompt("prompt", prompt, self.limits)
        limits, defaults, steps = self.limits, self.defaults, self.scorer.info.num_train_timesteps
        reward = parse_reward_params(
            **values, limits=limits, defaults=defaults, num_train_timesteps=steps
        )
        aligned = alignment or "step"
        if aligned not in ALIGNMENTS:
            raise InvalidRequest(
                f"alignment must be one of {', '.join(ALIGNMENTS)}; got {aligned!r}"
            )
        level = noise_level or "episode"
        if level not in VIDEO_NOISE_LEVELS:
            raise InvalidRequest(
                f"noise_level must be one of {', '.join(VIDEO_NOISE_LEVELS)}; got {level!r}"
            )
        if not 1 <= window <= self.max_window:
            raise InvalidRequest(f"window n must be in [1, {self.max_window}], got {window}")
        if not 1 <= stride <= window:
            raise InvalidRequest(
                f"stride must be in [1, n={window}] (a larger one leaves frames unscored), "
                f"got {stride}"
            )
        if episode_length > self.config.video_max_episode_frames:
            raise InvalidRequest(
                f"episode_length {episode_length} exceeds the limit of "
                f"{self.config.video_max_episode_frames} frames"
            )
        return SessionParams(
            prompt=prompt,
            n=int(window),
            stride=int(stride),
            seed=int(seed) if seed is not None else secrets.randbits(64),
            episode_length=int(episode_length) or None,
            alignment=aligned,  # type: ignore[arg-type]  # checked above
            noise_level=level,
            **asdict(reward),
        )

    @property
    def defaults(self) -> Defaults:
        """What a video start or clip gets for the reward parameters it leaves unset."""
        return self.config.video_defaults

    def open(self, params: SessionParams, cancel: Callable[[], object] | None = None):
        """A new session; raises SessionLimit."""
        return self.sessions.open(params, cancel)

    def close(self, session: VideoSession) -> None:
        """Free a session (idempotent)."""
        self.sessions.close(session)

    def _decode_frame(self, session: VideoSession, data: bytes, shape: list[int]) -> np.ndarray:
        """One frame's bytes -> (1, H, W, 3), the session's size, or InvalidRequest."""
        k = session.agg.frames
        if len(shape) != 3:
            raise InvalidRequest(f"frame {k}: shape must be (H, W, 3), got {shape}")
        try:
            frame = decode_frames(
                data, [1, *shape], max_frames=1, max_side=self.limits.max_frame_side
            )
        except WireError as e:
            raise InvalidRequest(f"frame {k}: {e}") from None
        if session.frame_shape is None:
            session.frame_shape = tuple(shape)
        elif tuple(shape) != session.frame_shape:
            h, w, _ = session.frame_shape
            raise InvalidRequest(
                f"frame {k} is {shape[0]}x{shape[1]}; this session's frames are {h}x{w}"
            )
        limit = self.config.video_max_episode_frames
        if session.params.episode_length:  # in frames: one more with the reset frame
            limit = session.params.episode_length + session.agg.offset
        if k >= limit:
            what = "episode_length" if session.params.episode_length else "the server's limit"
            raise InvalidRequest(f"frame {k} is one too many: {what} is {limit} frames")
        return frame

    def push(
        self, session: VideoSession, data: bytes, shape: list[int], deadline: float | None = None
    ) -> list[tuple[int, float]]:
        """Take one frame: encode it once, score the window it closes; the new final steps."""
        self.sessions.touch(session)
        frame = self._decode_frame(session, data, shape)
        self.stats.add("frames_received", 1)
        k = session.agg.frames
        scorer = _BatchedScorer(self, deadline)
        seeds = np.array([latent_seed(session.params.seed, k)], dtype=np.uint64)
        session.latents.append(scorer.encode([EncodeJob(frame, seeds)])[0][0])
        self._score(session, session.agg.add_frame(), scorer)
        self.sessions.touch(session)
        return session.agg.take_final()

    def finish(self, session: VideoSession, deadline: float | None = None):
        """Episode end: score the forced final window; every remaining step, now final."""
        self.sessions.touch(session)
        try:
            windows = session.agg.end()
        except ValueError as e:  # ended before its promised episode_length
            raise InvalidRequest(str(e)) from None
        self._score(session, windows, _BatchedScorer(self, deadline))
        return session.agg.take_final()

    def _score(self, session: VideoSession, windows: list[Window], scorer: _BatchedScorer) -> None:
        """Score windows of the session's cached latents (the newest ones) into its aggregator."""
        p = session.params
        t_seed = window_timestep_seed(p.seed, p.noise_level)
        t_seeds = None if t_seed is None else np.array([t_seed], np.uint64)
        for w in windows:
            cached = list(session.latents)[-w.length :]
            latents = torch.stack(cached)  # (length, C, h, w)
            job = WindowJob(
                latents, p.prompt, window_seed(p.seed, w.stop), **p.reward, timestep_seeds=t_seeds
            )
            terms = scorer.score([job])[0]
            session.agg.add_terms(w, terms.align, terms.rec, terms.rec_negative)

    def score_clip(
        self, frames: np.ndarray, params: SessionParams, deadline: float | None = None
    ) -> ClipScore:
        """A recorded episode (T, H, W, 3), scored offline through the shared batchers."""
        self.stats.add("frames_received", int(frames.shape[0]))
        return score_episode(
            _BatchedScorer(self, deadline),
            frames,
            params.prompt,
            params.n,
            params.stride,
            params.seed,
            **params.reward,
            alignment=params.alignment,
            noise_level=params.noise_level,
            encode_chunk=self.config.video_encode_batch,
        )

    def warmup(self) -> None:
        """Encode two dummy frames and score them as one window, so first calls pay no start-up."""
        frames = np.zeros((2, 64, 64, 3), np.uint8)
        latents = self.scorer.encode([EncodeJob(frames, np.zeros(2, np.uint64))])[0]
        self.scorer.score([WindowJob(latents, "warm-up", 0)])

    def close_all(self) -> None:
        self.closing.set()
        self.encoder.close()
        self.windows.close()


# -- the gRPC shell ----------------------------------------------------------------------------

_IDLE, _CLOSED, _GONE, _STOPPING = object(), object(), object(), object()
_STOP_POLL_S = 0.2
_CANCEL_GRACE_S = 0.5
"""How long an ended request stream waits to learn whether the client cancelled: grpcio can
end the request iterator of a cancelled call before it marks the call cancelled, so a cancel
would read as a half-close (INVALID_ARGUMENT) without this wait."""

SCORE_VIDEO_METHOD = "/tadpole.v1.VideoRewardService/ScoreVideo"
"""Its servicer handles unparseable messages itself (`tadpole.common.transport`)."""


class _Inbox:
    """Reads a request stream on its own thread, so the handler can wait with a timeout.

    The queue is small: a client that sends faster than frames are scored is held back by
    gRPC flow control, not buffered without bound. The stream's end is _CLOSED (the client
    half-closed) or _GONE (it cancelled or the stream broke); `context` tells them apart.
    """

    def __init__(self, requests: Iterator, context: grpc.ServicerContext, size: int = 4):
        self._queue: queue.Queue = queue.Queue(maxsize=size)
        self._context = context
        self._terminated = threading.Event()
        if not context.add_callback(self._terminated.set):
            self._terminated.set()  # the call already ended
        self._stopped = threading.Event()
        self._thread = threading.Thread(
            target=self._read, args=(requests,), name="tadpole-video-inbox", daemon=True
        )
        self._thread.start()

    def _put(self, item) -> None:
        while not self._stopped.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def _read(self, requests: Iterator) -> None:
        try:
            for message in requests:
                self._put(message)
                if self._stopped.is_set():
                    return
            # a half-close, unless the call turns out to be cancelled
            cancelled = self._terminated.wait(_CANCEL_GRACE_S) or not self._context.is_active()
            self._put(_GONE if cancelled else _CLOSED)
        except Exception:  # grpc.RpcError when the client cancels or the stream breaks
            self._put(_GONE)

    def get(self, timeout: float, stop: threading.Event | None = None):
        """The next request, or _CLOSED, _GONE, or _IDLE after `timeout` seconds.

        With `stop`, it gives _STOPPING soon (within _STOP_POLL_S) after `stop` is set.
        """
        until = time.monotonic() + timeout
        while True:
            left = until - time.monotonic()
            if left <= 0:
                return _IDLE
            try:
                return self._queue.get(timeout=left if stop is None else min(left, _STOP_POLL_S))
            except queue.Empty:
                if stop is not None and stop.is_set():
                    return _STOPPING

    def stop(self) -> None:
        self._stopped.set()


def _noise_range(msg) -> tuple[int, int] | None:
    return (msg.noise_range.low, msg.noise_range.high) if msg.HasField("noise_range") else None


def _opt(msg, name: str):
    return getattr(msg, name) if msg.HasField(name) else None


@dataclass
class _Taken:
    """Frames a stream has taken so far, and whether it was recorded (for its metrics)."""

    frames: int = 0
    recorded: bool = False


def _steps(finals: list[tuple[int, float]]) -> dict:
    return {"steps": [k for k, _ in finals], "rewards": [r for _, r in finals]}


class VideoRewardServicer(video_pb2_grpc.VideoRewardServiceServicer):
    """gRPC shell: decode, validate, drive the session, encode.

    With `metrics`, each stream is recorded once it ends (`"grpc-video"`: its status, its
    length, the frames it took) and each ScoreClip as one call (`"grpc-clip"`).
    """

    def __init__(
        self,
        ready: Callable[[], VideoCore | None],
        admission: Admission | None = None,
        metrics: RequestMetrics | None = None,
    ):
        self._ready = ready
        self._admission = admission
        self._metrics = metrics
        self._streams = 0
        self._lock = threading.Lock()

    def _take_stream(self, core: VideoCore) -> str | None:
        """Count a stream from its first byte: None if it may go on, else why not.

        (Its call slot, the server's bound on scoring calls, is taken by the server's pools.)
        """
        limit = core.config.video_max_sessions
        with self._lock:
            if self._streams >= limit:
                return f"{self._streams} video streams are open; the limit is {limit}"
            self._streams += 1
            return None

    def _end_stream(self) -> None:
        with self._lock:
            self._streams -= 1

    def _core(self, context: grpc.ServicerContext) -> VideoCore:
        core = self._ready()
        if core is None:
            abort(context, NotReady("the video model is still loading"))
        assert core is not None
        return core

    def _observe(self, protocol: str, code: grpc.StatusCode, started: float, frames: int) -> None:
        if self._metrics is not None:
            seconds = time.perf_counter() - started
            self._metrics.observe_request(protocol, code.name, seconds, frames)

    def ScoreVideo(self, request_iterator, context: grpc.ServicerContext):
        started, taken = time.perf_counter(), _Taken()

        def record(code: grpc.StatusCode) -> None:  # once per stream
            if not taken.recorded:
                taken.recorded = True
                self._observe("grpc-video", code, started, taken.frames)

        try:
            core = self._core(context)
            refused = self._take_stream(core)
            if refused is not None:
                abort(context, SessionLimit(refused))
            try:
                for response in self._stream(core, request_iterator, context, taken):
                    if response.done:  # recorded before the client can see its end
                        record(grpc.StatusCode.OK)
                    yield response
            finally:
                self._end_stream()
            # no end message: the client went away (a normal end was recorded above)
            record(grpc.StatusCode.CANCELLED)
        except GeneratorExit:  # grpcio closed the stream (client gone)
            record(grpc.StatusCode.CANCELLED)
            raise
        except BaseException:  # aborted: the status is set before the client sees it
            record(context.code() or grpc.StatusCode.UNKNOWN)
            raise

    def _stream(
        self, core: VideoCore, request_iterator, context: grpc.ServicerContext, taken: _Taken
    ):
        idle_s = core.config.video_idle_timeout_s
        start_s = core.config.video_start_timeout_s
        inbox = _Inbox(request_iterator, context)
        session: VideoSession | None = None

        def next_message(timeout: float):
            message = inbox.get(timeout, core.closing)
            if message is _STOPPING:
                abort(context, ShuttingDown())
            if is_unparseable(message):
                abort(context, InvalidRequest(unparseable_reason(message)))
            return message

        try:
            first = next_message(start_s)
            if first is _IDLE:
                abort(context, Expired(f"no start message in {start_s:g} s"))
            if first is _GONE:
                return
            if first is _CLOSED:
                abort(context, InvalidRequest("the stream closed without a start message"))
            if first.WhichOneof("message") != "start":
                abort(context, InvalidRequest("the first message must be a start message"))
            session = self._open(core, first.start, context)
            yield video_pb2.VideoResponse(started=_started(session.params))
            while True:
                message = next_message(idle_s)
                if message is _GONE:
                    return  # the client went away; finally frees the session
                if message is _IDLE:
                    why = f"no message for {idle_s:g} s (the session idle limit)"
                    abort(context, Expired(f"{why}; the session was dropped"))
                if message is _CLOSED:
                    why = "the stream closed before an end message"
                    abort(context, InvalidRequest(f"{why}; the session was dropped"))
                kind = message.WhichOneof("message")
                if kind == "frame":
                    finals = self._call(
                        context,
                        core.push,
                        session,
                        message.frame.frame,
                        list(message.frame.shape),
                        deadline_of(context),
                    )
                    taken.frames += 1
                    yield video_pb2.VideoResponse(frames=session.agg.frames, **_steps(finals))
                elif kind == "end":
                    finals = self._call(context, core.finish, session, deadline_of(context))
                    yield video_pb2.VideoResponse(
                        frames=session.agg.frames, done=True, **_steps(finals)
                    )
                    return
                else:
                    abort(
                        context, InvalidRequest("start may only be the first message of a stream")
                    )
        finally:
            inbox.stop()
            if session is not None:
                core.close(session)

    def _open(self, core: VideoCore, start, context: grpc.ServicerContext) -> VideoSession:
        try:
            params = core.parse_params(
                prompt=start.prompt,
                window=start.window,
                stride=start.stride,
                seed=_opt(start, "seed"),
                episode_length=start.episode_length,
                alignment=start.alignment,
                noise_level=start.noise_level,
                **reward_values(start),
            )
        except InvalidRequest as e:
            abort(context, e)
        try:
            session = core.open(params, cancel=context.cancel)
        except SessionLimit as e:
            abort(context, e)
        context.add_callback(lambda: core.close(session))  # broken stream: free at once
        return session

    def _call(self, context: grpc.ServicerContext, fn, *args):
        """Run a core step, mapping its failures through the status table."""
        try:
            return fn(*args)
        except Exception as e:
            abort(context, e)

    def ScoreClip(self, request: video_pb2.ScoreClipRequest, context: grpc.ServicerContext):
        started = time.perf_counter()
        try:
            response = self._admitted_clip(request, context)
        except BaseException:
            self._observe("grpc-clip", context.code() or grpc.StatusCode.UNKNOWN, started, 0)
            raise
        self._observe("grpc-clip", grpc.StatusCode.OK, started, len(response.rewards))
        return response

    def _admitted_clip(self, request: video_pb2.ScoreClipRequest, context: grpc.ServicerContext):
        core = self._core(context)
        admission, nbytes = self._admission, len(request.frames)
        if admission is None:
            return self._clip(core, request, context)
        refused = admission.try_bytes(nbytes)  # its call slot: taken by the server's pools
        if refused is not None:
            abort(context, Overloaded(refused))
        try:
            return self._clip(core, request, context)
        finally:
            admission.release_bytes(nbytes)

    def _clip(self, core: VideoCore, request, context: grpc.ServicerContext):
        try:
            frames = decode_frames(
                request.frames,
                list(request.shape),
                max_frames=core.config.video_max_clip_frames,
                max_side=core.limits.max_frame_side,
            )
            params = core.parse_params(
                prompt=request.prompt,
                window=request.window,
                stride=request.stride,
                seed=_opt(request, "seed"),
                episode_length=0,
                alignment=request.alignment,
                noise_level=request.noise_level,
                **reward_values(request),
            )
        except (WireError, InvalidRequest) as e:
            abort(context, e)
        result = self._call(context, core.score_clip, frames, params, deadline_of(context))
        return video_pb2.ScoreClipResponse(
            rewards=result.rewards.tolist(), seed=params.seed, windows=len(result.windows)
        )


def _started(p: SessionParams) -> video_pb2.VideoStarted:
    return video_pb2.VideoStarted(
        seed=p.seed,
        window=p.n,
        stride=p.stride,
        episode_length=p.episode_length or 0,
        noise_range=reward_pb2.NoiseRange(low=p.noise_range[0], high=p.noise_range[1]),
        w_align=p.w_align,
        w_rec=p.w_rec,
        params=reward_pb2.RewardParams(
            noise_range=reward_pb2.NoiseRange(low=p.noise_range[0], high=p.noise_range[1]),
            w_align=p.w_align,
            w_rec=p.w_rec,
            noise_samples=p.noise_samples,
            variant=p.variant,
            negative_prompt=p.negative_prompt or "",
            normalization=p.normalization,
        ),
        alignment=p.alignment,
        noise_level=p.noise_level,
    )


def add_video_service(
    grpc_server: grpc.Server,
    ready: Callable[[], VideoCore | None],
    *,
    admission: Admission | None = None,
    metrics: RequestMetrics | None = None,
) -> None:
    """Attach the video servicer to a grpc.server; `ready()` is None while the model loads.

    Each open stream holds one of the server's worker threads for its lifetime. It counts
    against video_max_sessions from its first byte, and against the server's work pool (built
    by `tadpole.common.grpc_server`), so the other pools stay free for health and GetInfo.
    `admission` bounds the request bytes a ScoreClip holds.
    """
    video_pb2_grpc.add_VideoRewardServiceServicer_to_server(
        VideoRewardServicer(ready, admission, metrics), grpc_server
    )
