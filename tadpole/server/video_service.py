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

The servicer is attached to any grpc.server with `add_video_service(server, ready)`. The work it
hands on is `tadpole.server.video_core` (`VideoCore`: the batched scorer and what a stream does)
and the sessions are `tadpole.server.video_sessions`.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import grpc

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
from tadpole.server.metrics import RequestMetrics, observe_unary
from tadpole.server.requests import (
    reward_values,
)
from tadpole.server.video_core import VideoCore
from tadpole.server.video_sessions import SessionParams, VideoSession

log = logging.getLogger("tadpole.server.video")

VIDEO_SERVICE_NAME = video_pb2.DESCRIPTOR.services_by_name["VideoRewardService"].full_name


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
        return observe_unary(
            self._metrics,
            "grpc-clip",
            context,
            lambda: self._admitted_clip(request, context),
            lambda r: len(r.rewards),
        )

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
