"""Client library for the reward service: `RewardClient` (sync) and `AsyncRewardClient` (asyncio).

Installs light: numpy, grpcio and protobuf only (no torch, diffusers or MuJoCo).

    from tadpole.client import RewardClient
    with RewardClient("127.0.0.1:50051") as client:
        result = client.score(frames, "a person standing")   # frames: (H,W,3) or (N,H,W,3)
        result.rewards, result.align, result.rec               # numpy arrays, one per frame

Every call has a deadline. Transient failures (UNAVAILABLE, RESOURCE_EXHAUSTED, ABORTED) are
retried by gRPC's own retry policy (capped exponential backoff with jitter), never INTERNAL or
UNKNOWN; `retry=False` turns that off for a caller with its own retry loop (see
`tadpole.common.channels`). Several addresses are balanced round-robin. Batches larger
than the server's per-request limits are split, the parts sent concurrently and the results
joined in order. `token=` sends `authorization: Bearer <token>` with every call; `tls=True`
verifies the server against the system roots, `tls="ca.pem"` against that CA file.
Video sessions (`client.video_session`, `client.score_clip`) run on the same channel with the
same credentials, retry policy and token.

`TadpoleReward`, `TadpoleVectorReward` and `TadpoleVideoReward`, the Gymnasium wrappers, are
importable from here too (loaded from `tadpole.gym` on first use, so the client installs
without gymnasium; `tadpole.gym` imports only `tadpole.common`, never this module).
"""

from __future__ import annotations

import asyncio
import os
import time
import uuid
from collections.abc import Sequence
from typing import Any

import grpc
import numpy as np
from grpc import aio
from grpc_health.v1 import health_pb2, health_pb2_grpc

from tadpole.common.batcher import CALLER_HEADER
from tadpole.common.channels import (
    RETRYABLE,
    SERVICE,
    Tls,
    auth_metadata,
    channel_credentials,
    channel_options,
    channel_target,
)
from tadpole.common.scoring import RewardResult, Seeds
from tadpole.common.wire import as_frame_batch
from tadpole.protos import reward_pb2, reward_pb2_grpc
from tadpole.video_client import ClipResult, VideoSession, score_clip

__all__ = [
    "RETRYABLE",
    "AsyncRewardClient",
    "ClipResult",
    "DeadlineExceeded",
    "RewardClient",
    "RewardResult",
    "build_request",
    "channel_credentials",
    "channel_options",
    "channel_target",
    "join_results",
]

REQUEST_HEADROOM_BYTES = 4096
"""Room left in each message for the non-frame fields (prompt, shape, seeds)."""


def build_request(
    frames: np.ndarray,
    prompt: str,
    seeds: Seeds,
    noise_range: tuple[int, int] | None,
    w_align: float | None,
    w_rec: float | None,
    noise_samples: int,
    *,
    variant: str = "",
    negative_prompt: str = "",
    timestep_seeds: Seeds = None,
) -> reward_pb2.ScoreRequest:
    """A ScoreRequest for a (N, H, W, 3) uint8 batch."""
    request = reward_pb2.ScoreRequest(
        prompt=prompt,
        frames=frames.tobytes(),
        shape=list(frames.shape),
        seeds=[] if seeds is None else [int(s) for s in seeds],
        noise_samples=noise_samples,
        variant=variant,
        negative_prompt=negative_prompt,
        timestep_seeds=[] if timestep_seeds is None else [int(s) for s in timestep_seeds],
    )
    if noise_range is not None:
        request.noise_range.low, request.noise_range.high = noise_range
    if w_align is not None:
        request.w_align = w_align
    if w_rec is not None:
        request.w_rec = w_rec
    return request


def join_results(responses: Sequence[reward_pb2.ScoreResponse]) -> RewardResult:
    """Concatenate chunk responses in order."""

    def cat(name: str, dtype: Any) -> np.ndarray:
        return np.concatenate([np.asarray(getattr(r, name), dtype=dtype) for r in responses])

    return RewardResult(
        rewards=cat("rewards", np.float32),
        align=cat("align", np.float32),
        rec=cat("rec", np.float32),
        seeds=cat("seeds", np.uint64),
        timesteps=cat("timesteps", np.int32),
        rec_negative=cat("rec_negative", np.float32),
    )


def chunk_frames(frame_bytes: int, max_message_bytes: int, limits: reward_pb2.Limits) -> int:
    """Frames per request that respect the server's limits and both sides' message sizes."""
    largest = min(max_message_bytes, limits.max_message_bytes or max_message_bytes)
    by_size = max(1, (largest - REQUEST_HEADROOM_BYTES) // frame_bytes)
    return int(min(limits.max_request_frames or by_size, by_size))


class DeadlineExceeded(grpc.RpcError):
    """A Score call's deadline passed; the details say how much work it was and what to raise.

    It is a `grpc.RpcError` with `code()` DEADLINE_EXCEEDED, so callers that check codes
    keep working."""

    def __init__(self, cause: grpc.RpcError, timeout_s: float, frames: int, noise_samples: int):
        super().__init__()
        draws = f" x {noise_samples} noise draws" if noise_samples > 1 else ""
        self._details = (
            f"{cause.details()}: the deadline of {timeout_s:g} s for {frames} frame(s){draws} "
            "passed. A real diffusion model on a CPU or a busy server needs more: raise "
            "RewardClient(timeout_s=...) or score(timeout_s=...)"
        )

    def code(self) -> grpc.StatusCode:
        return grpc.StatusCode.DEADLINE_EXCEEDED

    def details(self) -> str:
        return self._details

    def __str__(self) -> str:
        return f"DEADLINE_EXCEEDED: {self._details}"


def explain_deadline(
    error: grpc.RpcError, timeout_s: float, frames: int, noise_samples: int
) -> grpc.RpcError:
    """`error`, or for DEADLINE_EXCEEDED a `DeadlineExceeded` that says what to raise."""
    if error.code() != grpc.StatusCode.DEADLINE_EXCEEDED:
        return error
    return DeadlineExceeded(error, timeout_s, frames, noise_samples)


class _ClientBase:
    """What the sync and async clients share: target, credentials, metadata, channel, stub,
    request plans. `_grpc` is the module whose channels a client uses (grpc or grpc.aio)."""

    _grpc: Any = grpc

    def __init__(
        self,
        addresses: str | Sequence[str],
        *,
        token: str | None = None,
        tls: Tls = False,
        timeout_s: float = 30.0,
        max_message_bytes: int = 64 * 1024 * 1024,
        retry: bool = True,
        max_reconnect_backoff_s: float = 5.0,
    ):
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        if max_reconnect_backoff_s <= 0:
            raise ValueError(
                f"max_reconnect_backoff_s must be positive, got {max_reconnect_backoff_s}"
            )
        self.timeout_s = timeout_s
        self.max_message_bytes = max_message_bytes
        self.retry = retry
        self.target = channel_target(addresses)
        self._options = channel_options(
            max_message_bytes, retry=retry, max_reconnect_backoff_s=max_reconnect_backoff_s
        )
        self._credentials = channel_credentials(tls)
        self._metadata = (*auth_metadata(token), (CALLER_HEADER, uuid.uuid4().hex))
        self._limits: reward_pb2.Limits | None = None
        if self._credentials is None:
            self.channel = self._grpc.insecure_channel(self.target, options=self._options)
        else:
            self.channel = self._grpc.secure_channel(self.target, self._credentials, self._options)
        self.stub = reward_pb2_grpc.RewardServiceStub(self.channel)

    def _timeout(self, timeout_s: float | None) -> float:
        return self.timeout_s if timeout_s is None else timeout_s

    @staticmethod
    def _batch(frames: np.ndarray, seeds: Seeds, timestep_seeds: Seeds = None) -> np.ndarray:
        batch = as_frame_batch(frames)
        if seeds is not None and len(seeds) != batch.shape[0]:
            raise ValueError(f"{len(seeds)} seeds for {batch.shape[0]} frames")
        if timestep_seeds is not None and len(timestep_seeds) != batch.shape[0]:
            raise ValueError(f"{len(timestep_seeds)} timestep seeds for {batch.shape[0]} frames")
        return batch

    @staticmethod
    def _requests(
        batch: np.ndarray,
        chunk: int,
        prompt: str,
        seeds: Seeds,
        timestep_seeds: Seeds = None,
        **options: Any,
    ) -> list[reward_pb2.ScoreRequest]:
        """The batch as requests of at most `chunk` frames each, in order."""
        return [
            build_request(
                batch[start : start + chunk],
                prompt,
                None if seeds is None else seeds[start : start + chunk],
                timestep_seeds=(
                    None if timestep_seeds is None else timestep_seeds[start : start + chunk]
                ),
                **options,
            )
            for start in range(0, batch.shape[0], chunk)
        ]


class RewardClient(_ClientBase):
    """Synchronous client for `tadpole.v1.RewardService`.

    `RewardClient(addresses, *, token=None, tls=False, timeout_s=30.0,
    max_message_bytes=64 MiB)`: one address, a comma list or a list (round-robin), or a
    gRPC target such as `dns:///reward:50051`.
    """

    _grpc = grpc

    def info(self, timeout_s: float | None = None) -> reward_pb2.Info:
        """The server's models, defaults, limits and version."""
        return self.stub.GetInfo(
            reward_pb2.GetInfoRequest(), timeout=self._timeout(timeout_s), metadata=self._metadata
        )

    def _chunk_frames(self, frame_bytes: int) -> int:
        if self._limits is None:
            self._limits = self.info().limits
        return chunk_frames(frame_bytes, self.max_message_bytes, self._limits)

    def score(
        self,
        frames: np.ndarray,
        prompt: str,
        seeds: Seeds = None,
        *,
        noise_range: tuple[int, int] | None = None,
        w_align: float | None = None,
        w_rec: float | None = None,
        noise_samples: int = 0,
        variant: str = "",
        negative_prompt: str = "",
        timestep_seeds: Seeds = None,
        timeout_s: float | None = None,
    ) -> RewardResult:
        """Score one frame (H, W, 3) or a batch (N, H, W, 3) of uint8 RGB against `prompt`.

        Unset options take the server's defaults; `variant` ("paper", "rec", "contrastive"
        with `negative_prompt`) picks how align and rec become the reward (see reward.proto).
        `timestep_seeds` (one per frame) draw the frames' noise levels: frames that share one
        share t (one per episode is the authors' way); unset, t comes from each frame's seed.
        """
        batch = self._batch(frames, seeds, timestep_seeds)
        n = batch.shape[0]
        chunk = n if n == 1 else self._chunk_frames(batch[0].nbytes)
        requests = self._requests(
            batch,
            chunk,
            prompt,
            seeds,
            timestep_seeds,
            noise_range=noise_range,
            w_align=w_align,
            w_rec=w_rec,
            noise_samples=noise_samples,
            variant=variant,
            negative_prompt=negative_prompt,
        )
        timeout = self._timeout(timeout_s)
        try:
            if len(requests) == 1:
                return join_results(
                    [self.stub.Score(requests[0], timeout=timeout, metadata=self._metadata)]
                )
        except grpc.RpcError as e:
            raise explain_deadline(e, timeout, n, noise_samples) from None
        calls = [
            self.stub.Score.future(r, timeout=timeout, metadata=self._metadata) for r in requests
        ]
        try:
            return join_results([call.result() for call in calls])
        except grpc.RpcError as e:
            raise explain_deadline(e, timeout, n, noise_samples) from None
        finally:
            for call in calls:
                call.cancel()  # a no-op for finished calls; drops the rest after an error

    @property
    def metadata(self) -> tuple[tuple[str, str], ...]:
        """The call metadata every call of this client sends (the bearer token, if any)."""
        return self._metadata

    def video_session(self, prompt: str, n: int, stride: int, **options: Any) -> VideoSession:
        """A streaming Video-TADPoLe session on this client's channel, with its credentials,
        retry policy and token: send each frame once, get per-step rewards as they become
        final. `options` are `VideoSession`'s (seed, episode_length, noise_range, ...)."""
        options.setdefault("timeout_s", None)
        return VideoSession(self.channel, prompt, n, stride, metadata=self._metadata, **options)

    def score_clip(
        self, frames: np.ndarray, prompt: str, n: int, stride: int, **options: Any
    ) -> ClipResult:
        """Scores a recorded episode (T, H, W, 3) in one call: one reward per step, the same
        as streaming it with the same seed (see `tadpole.video_client.score_clip`)."""
        options.setdefault("timeout_s", self.timeout_s)
        return score_clip(
            self.channel, frames, prompt, n, stride, metadata=self._metadata, **options
        )

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        """Block until the server's health check says SERVING."""
        from tadpole.health import wait_serving

        wait_serving(self.channel, SERVICE, timeout_s)

    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> RewardClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class AsyncRewardClient(_ClientBase):
    """The asyncio twin of `RewardClient` (grpc.aio): the same arguments, `await`ed calls.

    Create it inside the running event loop (grpc.aio binds its channel to that loop).
    """

    _grpc = aio

    async def info(self, timeout_s: float | None = None) -> reward_pb2.Info:
        """The server's models, defaults, limits and version."""
        return await self.stub.GetInfo(
            reward_pb2.GetInfoRequest(), timeout=self._timeout(timeout_s), metadata=self._metadata
        )

    async def _chunk_frames(self, frame_bytes: int) -> int:
        if self._limits is None:
            self._limits = (await self.info()).limits
        return chunk_frames(frame_bytes, self.max_message_bytes, self._limits)

    async def score(
        self,
        frames: np.ndarray,
        prompt: str,
        seeds: Seeds = None,
        *,
        noise_range: tuple[int, int] | None = None,
        w_align: float | None = None,
        w_rec: float | None = None,
        noise_samples: int = 0,
        variant: str = "",
        negative_prompt: str = "",
        timestep_seeds: Seeds = None,
        timeout_s: float | None = None,
    ) -> RewardResult:
        """Score one frame (H, W, 3) or a batch (N, H, W, 3) of uint8 RGB against `prompt`.

        Unset options take the server's defaults; `variant` ("paper", "rec", "contrastive"
        with `negative_prompt`) picks how align and rec become the reward (see reward.proto).
        `timestep_seeds` (one per frame) draw the frames' noise levels: frames that share one
        share t (one per episode is the authors' way); unset, t comes from each frame's seed.
        """
        batch = self._batch(frames, seeds, timestep_seeds)
        n = batch.shape[0]
        chunk = n if n == 1 else await self._chunk_frames(batch[0].nbytes)
        requests = self._requests(
            batch,
            chunk,
            prompt,
            seeds,
            timestep_seeds,
            noise_range=noise_range,
            w_align=w_align,
            w_rec=w_rec,
            noise_samples=noise_samples,
            variant=variant,
            negative_prompt=negative_prompt,
        )
        timeout = self._timeout(timeout_s)
        tasks = [
            asyncio.ensure_future(self.stub.Score(r, timeout=timeout, metadata=self._metadata))
            for r in requests
        ]
        try:
            return join_results(await asyncio.gather(*tasks))
        except grpc.RpcError as e:
            raise explain_deadline(e, timeout, n, noise_samples) from None
        finally:
            for task in tasks:
                task.cancel()  # a no-op for finished calls; drops the rest after an error

    async def wait_ready(self, timeout_s: float = 60.0) -> None:
        """Wait until the server's health check says SERVING; TimeoutError after `timeout_s`."""
        stub = health_pb2_grpc.HealthStub(self.channel)
        until = time.monotonic() + timeout_s
        last = "no answer"
        while time.monotonic() < until:
            try:
                status = await stub.Check(health_pb2.HealthCheckRequest(service=SERVICE), timeout=1)
                if status.status == health_pb2.HealthCheckResponse.SERVING:
                    return
                last = health_pb2.HealthCheckResponse.ServingStatus.Name(status.status)
            except grpc.RpcError as e:
                last = f"{e.code().name}: {e.details()}"
            await asyncio.sleep(0.05)
        raise TimeoutError(f"{SERVICE} not SERVING after {timeout_s} s ({last})")

    async def close(self) -> None:
        await self.channel.close()

    async def __aenter__(self) -> AsyncRewardClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


def __getattr__(name: str) -> Any:
    """The Gymnasium wrappers, imported on first use (gymnasium is an optional dependency).

    One way only: `tadpole.gym` imports `tadpole.common`, never this module."""
    if name in ("TadpoleReward", "TadpoleVectorReward", "TadpoleVideoReward"):
        import importlib

        from tadpole.common.extras import require

        try:
            module = importlib.import_module("tadpole.gym")
        except ModuleNotFoundError as e:  # no gymnasium: one line saying how to install it
            raise require(e, f"tadpole.client.{name}", "gym") from None
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def client_from_flags(
    server: str, *, token: str | None, tls_ca: str | None, timeout_s: float
) -> RewardClient:
    """The client the CLI commands build from `--server`, `--token` (else `TADPOLE_TOKEN`, read
    here at the entry point), `--tls-ca` (a CA file; unset: plaintext) and `--timeout`."""
    from tadpole.common.auth import TOKEN_ENV

    if token is None:
        token = os.environ.get(TOKEN_ENV) or None
    return RewardClient(server, timeout_s=timeout_s, token=token, tls=tls_ca or False)
