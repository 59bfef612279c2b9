"""Client library for video rewards (Video-TADPoLe): one streaming session per episode.

Installs light: numpy, grpcio and protobuf only.

    from tadpole.client import RewardClient
    client = RewardClient("127.0.0.1:50051", token=..., tls=...)
    with client.video_session("a person walking", n=4, stride=2) as s:
        for frame in frames:            # each frame once, as it is rendered after a step
            finals = s.send(frame)      # [(step, reward), ...] that became final so far
        finals += s.end()               # the rest: every step is final now
    s.rewards()                         # (T,) float32, step k's reward at index k

Rewards arrive with a delay: step k's reward is final once the last window that can contain
frame k has been scored, n - 1 to n + stride - 2 frames later (at episode end for the last
steps). `send` does not wait for the server unless `wait=True` (or `max_in_flight` frames
are unanswered); a server error (a bad frame,
an idle session) is raised by the next `send` or `end` as the grpc.RpcError it came with.
`score_clip` scores a recorded episode in one call, with the same rewards for the same seed.

A session made by `RewardClient.video_session` (or `client.score_clip`) runs on that client's
channel with its credentials, retry policy and bearer token. Given an address instead, a
session opens its own channel with the same settings (`token=`, `tls=`); given a bare
`grpc.Channel`, it sends `metadata=` with the call.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import grpc
import numpy as np

from tadpole.common.channels import (
    Tls,
    auth_metadata,
    channel_credentials,
    channel_options,
    channel_target,
)
from tadpole.common.wire import WireError, as_frame_batch
from tadpole.protos import video_pb2, video_pb2_grpc

Metadata = Sequence[tuple[str, str]]

Final = tuple[int, float]
"""(step, reward): a step whose reward is final."""

_DONE = object()


def _channel(
    target: grpc.Channel | str,
    max_message_bytes: int,
    metadata: Metadata,
    token: str | None,
    tls: Tls,
) -> tuple[grpc.Channel, tuple[tuple[str, str], ...], bool]:
    """(channel, metadata, owned): a given channel, or a new one to an address with the
    client's options (retry policy), credentials and token."""
    extra = auth_metadata(token)
    if isinstance(target, str):
        options = channel_options(max_message_bytes)
        credentials = channel_credentials(tls)
        address = channel_target(target)
        if credentials is None:
            channel = grpc.insecure_channel(address, options=options)
        else:
            channel = grpc.secure_channel(address, credentials, options)
        return channel, (*metadata, *extra), True
    if tls:
        raise ValueError("tls= is for an address; a given channel has its own credentials")
    return target, (*metadata, *extra), False


def _set_common(message: Any, seed: int | None, options: dict[str, Any]) -> None:
    """Sets the session's seed and reward options (each unset keeps the server default).

    `noise_range`, `w_align`, `w_rec` and `alignment` are fields of the message; `variant`,
    `negative_prompt` and `noise_samples` go in its `params` (RewardParams), where it has one.
    """
    if seed is not None:
        message.seed = int(seed)
    top = message.DESCRIPTOR.fields_by_name
    nested = message.params.DESCRIPTOR.fields_by_name if "params" in top else {}
    settable = {n for n in top if n not in _NOT_OPTIONS} | set(nested)
    for name, value in options.items():
        if value is None:
            continue
        if name not in settable:
            raise ValueError(
                f"this server contract has no video option {name!r} "
                f"(known: {', '.join(sorted(settable))})"
            )
        target = message if name in top else message.params
        field = target.DESCRIPTOR.fields_by_name[name]
        if name == "noise_range":
            target.noise_range.low, target.noise_range.high = (int(v) for v in value)
        elif field.enum_type is not None and isinstance(value, str):
            setattr(target, name, _enum_value(field, value))
        else:
            setattr(target, name, value)


_NOT_OPTIONS = frozenset({"prompt", "window", "stride", "seed", "frames", "shape", "params"})


def _enum_value(field: Any, value: str) -> int:
    """An enum field's number from a lower-case name ("reset" for ALIGNMENT_RESET or RESET)."""
    names = field.enum_type.values_by_name
    for candidate in (value, value.upper(), f"{field.name}_{value}".upper()):
        if candidate in names:
            return int(names[candidate].number)
    raise ValueError(f"{field.name} must be one of {', '.join(names)}, got {value!r}")


def _one_frame(frame: np.ndarray) -> np.ndarray:
    """A (H, W, 3) uint8 frame, contiguous; WireError otherwise."""
    batch = as_frame_batch(frame)
    if batch.shape[0] != 1:
        raise WireError(f"send one frame (H, W, 3) at a time, got {np.shape(frame)}")
    return batch[0]


class VideoSession:
    """One episode streamed to `tadpole.v1.VideoRewardService/ScoreVideo`."""

    def __init__(
        self,
        target: grpc.Channel | str,
        prompt: str,
        n: int,
        stride: int,
        *,
        episode_length: int | None = None,
        seed: int | None = None,
        timeout_s: float | None = None,
        max_in_flight: int = 64,
        max_message_bytes: int = 64 * 1024 * 1024,
        metadata: Metadata = (),
        token: str | None = None,
        tls: Tls = False,
        **options: Any,
    ):
        """`options`: the reward settings the server takes (`noise_range`, `w_align`,
        `w_rec`, and `variant`, `negative_prompt`, ... where video.proto has them)."""
        if max_in_flight < 1:
            raise ValueError(f"max_in_flight must be at least 1, got {max_in_flight}")
        self.max_in_flight = max_in_flight
        """Frames sent but not yet answered before `send` waits (bounds client memory)."""
        start = video_pb2.VideoStart(
            prompt=prompt, window=n, stride=stride, episode_length=episode_length or 0
        )
        _set_common(start, seed, options)
        self._channel, metadata, self._owned = _channel(
            target, max_message_bytes, metadata, token, tls
        )
        self._outbox: queue.Queue = queue.Queue()
        self._outbox.put(video_pb2.VideoRequest(start=start))
        self._inbox: queue.Queue = queue.Queue()
        stub = video_pb2_grpc.VideoRewardServiceStub(self._channel)
        self._call = stub.ScoreVideo(self._requests(), timeout=timeout_s, metadata=metadata)
        self._reader = threading.Thread(target=self._read, name="tadpole-video-client", daemon=True)
        self._reader.start()
        self._started: video_pb2.VideoStarted | None = None
        self._error: grpc.RpcError | None = None
        self._rewards: dict[int, float] = {}
        self._sent = 0
        self._acked = 0
        self._ended = False
        self.done = False
        """Every step is final (the end was answered)."""

    def _requests(self) -> Iterator[video_pb2.VideoRequest]:
        while True:
            message = self._outbox.get()
            if message is _DONE:
                return
            yield message

    def _read(self) -> None:
        try:
            for response in self._call:
                self._inbox.put(response)
        except grpc.RpcError as e:
            self._inbox.put(e)
        self._inbox.put(_DONE)

    def _take(self, response) -> list[Final]:
        if isinstance(response, grpc.RpcError):
            self._error = response
            raise response
        if response.HasField("started"):
            self._started = response.started
        finals = list(zip(response.steps, response.rewards, strict=True))
        self._rewards.update(finals)
        self._acked = max(self._acked, response.frames)
        self.done = self.done or response.done
        return [(int(k), float(r)) for k, r in finals]

    def _drain(self, until=None, timeout_s: float | None = None) -> list[Final]:
        """Take what has arrived; with `until`, block until until() holds."""
        if self._error is not None:
            raise self._error
        finals: list[Final] = []
        while True:
            if until is not None and until():
                return finals
            try:
                item = self._inbox.get(block=until is not None, timeout=timeout_s)
            except queue.Empty:
                if until is None:
                    return finals
                raise TimeoutError("no answer from the reward server in time") from None
            if item is _DONE:
                self._inbox.put(_DONE)  # keep the marker for later calls
                if until is not None and not until():
                    raise RuntimeError("the video stream ended early")
                return finals
            finals += self._take(item)

    @property
    def started(self) -> video_pb2.VideoStarted:
        """The session as the server runs it (seed, window, stride, ...); waits for it."""
        self._drain(until=lambda: self._started is not None)
        assert self._started is not None
        return self._started

    @property
    def seed(self) -> int:
        """The session seed (the one given, or the one the server drew)."""
        return int(self.started.seed)

    def send(self, frame: np.ndarray, *, wait: bool = False) -> list[Final]:
        """Stream one (H, W, 3) uint8 frame; the (step, reward) pairs final so far.

        With `wait`, block until the server has taken this frame (and scored any window it
        closed), so the result holds every step final as of this frame.
        """
        if self._ended:
            raise RuntimeError("the session has ended")
        image = _one_frame(frame)
        message = video_pb2.VideoFrame(frame=image.tobytes(), shape=list(image.shape))
        room = self._sent - self.max_in_flight  # wait until at most max_in_flight - 1 are out
        finals = self._drain(until=lambda: self._acked > room)
        self._outbox.put(video_pb2.VideoRequest(frame=message))
        self._sent += 1
        sent = self._sent
        finals += self._drain(until=(lambda: self._acked >= sent) if wait else None)
        return finals

    def end(self, timeout_s: float | None = None) -> list[Final]:
        """End the episode; the remaining (step, reward) pairs. Every step is final after it."""
        if not self._ended:
            self._ended = True
            self._outbox.put(video_pb2.VideoRequest(end=video_pb2.VideoEnd()))
            self._outbox.put(_DONE)
        return self._drain(until=lambda: self.done, timeout_s=timeout_s)

    def rewards(self) -> np.ndarray:
        """(steps final so far,) float32: step k's reward at index k."""
        return np.array([self._rewards[k] for k in range(len(self._rewards))], np.float32)

    def close(self) -> None:
        """Cancel the stream if the episode did not end (the server frees the session)."""
        if not self.done:
            self._call.cancel()
        self._outbox.put(_DONE)
        self._reader.join(5.0)
        if self._owned:
            self._channel.close()

    def __enter__(self) -> VideoSession:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def video_session(
    channel: grpc.Channel | str, prompt: str, n: int, stride: int, **kwargs: Any
) -> VideoSession:
    """A VideoSession on a channel or address (`RewardClient.video_session` is the usual way)."""
    return VideoSession(channel, prompt, n, stride, **kwargs)


@dataclass(frozen=True)
class ClipResult:
    """Per-step rewards of a recorded episode."""

    rewards: np.ndarray
    """(T,) float32."""
    seed: int
    windows: int


def score_clip(
    target: grpc.Channel | str,
    frames: np.ndarray,
    prompt: str,
    n: int,
    stride: int,
    *,
    seed: int | None = None,
    timeout_s: float = 60.0,
    metadata: Metadata = (),
    token: str | None = None,
    tls: Tls = False,
    **options: Any,
) -> ClipResult:
    """Score a recorded episode (T, H, W, 3) in one call: one reward per frame.

    `options` as for `VideoSession`; `client.score_clip(...)` uses a client's channel and token.
    """
    batch = as_frame_batch(frames)
    request = video_pb2.ScoreClipRequest(
        prompt=prompt,
        frames=batch.tobytes(),
        shape=list(batch.shape),
        window=n,
        stride=stride,
    )
    _set_common(request, seed, options)
    channel, metadata, owned = _channel(target, 64 * 1024 * 1024, metadata, token, tls)
    try:
        stub = video_pb2_grpc.VideoRewardServiceStub(channel)
        response = stub.ScoreClip(request, timeout=timeout_s, metadata=metadata)
    finally:
        if owned:
            channel.close()
    return ClipResult(
        np.asarray(response.rewards, np.float32), int(response.seed), response.windows
    )


def steps_to_array(finals: Sequence[Final], length: int) -> np.ndarray:
    """(length,) float32 rewards from (step, reward) pairs (NaN where missing)."""
    out = np.full(length, np.nan, np.float32)
    for k, r in finals:
        out[k] = r
    return out
