"""Client library for the reward service: `RewardClient` (sync) over gRPC.

Installs light: numpy, grpcio and protobuf only (no torch, diffusers or MuJoCo).

    from tadpole.client import RewardClient
    with RewardClient("127.0.0.1:50051") as client:
        result = client.score(frames, "a person standing")   # frames: (H,W,3) or (N,H,W,3)
        result.rewards, result.align, result.rec               # numpy arrays, one per frame

Every call has a deadline. UNAVAILABLE is retried by gRPC's own retry policy (capped
exponential backoff with jitter); several addresses are balanced round-robin. Batches larger
than the server's per-request limits are split and the results joined in order.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass

import grpc
import numpy as np

from tadpole.protos import reward_pb2, reward_pb2_grpc
from tadpole.wire import as_frame_batch

SERVICE = "tadpole.v1.RewardService"

_SERVICE_CONFIG = {
    "loadBalancingConfig": [{"round_robin": {}}],
    "methodConfig": [
        {
            "name": [{"service": SERVICE}],
            "waitForReady": True,
            "retryPolicy": {
                "maxAttempts": 5,
                "initialBackoff": "0.1s",
                "maxBackoff": "2s",
                "backoffMultiplier": 2,
                "retryableStatusCodes": ["UNAVAILABLE"],
            },
        }
    ],
}


@dataclass(frozen=True)
class RewardResult:
    """Per-frame results, each (N,)."""

    rewards: np.ndarray
    align: np.ndarray
    rec: np.ndarray
    seeds: np.ndarray
    timesteps: np.ndarray


def channel_target(addresses: str | Sequence[str]) -> str:
    """One gRPC target for one address, a DNS name, or a list of IP:port addresses."""
    if isinstance(addresses, str):
        return addresses
    addresses = list(addresses)
    if len(addresses) == 1:
        return addresses[0]
    if not addresses:
        raise ValueError("no server addresses given")
    hosts = [a.rsplit(":", 1)[0] for a in addresses]
    if all(h.startswith("[") for h in hosts):
        return "ipv6:" + ",".join(addresses)
    if all(h.replace(".", "").isdigit() or h == "localhost" for h in hosts):
        return "ipv4:" + ",".join(a.replace("localhost", "127.0.0.1") for a in addresses)
    raise ValueError(
        "several addresses must all be IP:port literals; for host names, give one DNS name "
        f"that resolves to every server (round-robin applies). Got {addresses}"
    )


def channel_options(max_message_bytes: int) -> list[tuple[str, object]]:
    """Channel options shared by the sync and async clients."""
    return [
        ("grpc.service_config", json.dumps(_SERVICE_CONFIG)),
        ("grpc.enable_retries", 1),
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.max_receive_message_length", max_message_bytes),
    ]


def build_request(
    frames: np.ndarray,
    prompt: str,
    seeds: Sequence[int] | np.ndarray | None,
    noise_range: tuple[int, int] | None,
    w_align: float | None,
    w_rec: float | None,
    noise_samples: int,
) -> reward_pb2.ScoreRequest:
    """A ScoreRequest for a (N, H, W, 3) uint8 batch."""
    request = reward_pb2.ScoreRequest(
        prompt=prompt,
        frames=frames.tobytes(),
        shape=list(frames.shape),
        seeds=[] if seeds is None else [int(s) for s in seeds],
        noise_samples=noise_samples,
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

    def cat(name: str, dtype) -> np.ndarray:
        return np.concatenate([np.asarray(getattr(r, name), dtype=dtype) for r in responses])

    return RewardResult(
        rewards=cat("rewards", np.float32),
        align=cat("align", np.float32),
        rec=cat("rec", np.float32),
        seeds=cat("seeds", np.uint64),
        timesteps=cat("timesteps", np.int32),
    )


class RewardClient:
    """Synchronous client for `tadpole.v1.RewardService`."""

    def __init__(
        self,
        addresses: str | Sequence[str],
        *,
        timeout_s: float = 30.0,
        max_message_bytes: int = 64 * 1024 * 1024,
    ):
        self.timeout_s = timeout_s
        self.max_message_bytes = max_message_bytes
        self.channel = grpc.insecure_channel(
            channel_target(addresses), options=channel_options(max_message_bytes)
        )
        self.stub = reward_pb2_grpc.RewardServiceStub(self.channel)
        self._limits: reward_pb2.Limits | None = None

    def info(self, timeout_s: float | None = None) -> reward_pb2.Info:
        """The server's models, defaults, limits and version."""
        return self.stub.GetInfo(reward_pb2.GetInfoRequest(), timeout=timeout_s or self.timeout_s)

    def _chunk_frames(self, frame_bytes: int) -> int:
        """Frames per request that respect the server's limits and the message size."""
        if self._limits is None:
            self._limits = self.info().limits
        by_size = max(
            1, (min(self.max_message_bytes, self._limits.max_message_bytes) - 4096) // frame_bytes
        )
        return int(min(self._limits.max_request_frames or by_size, by_size))

    def score(
        self,
        frames: np.ndarray,
        prompt: str,
        seeds: Sequence[int] | np.ndarray | None = None,
        *,
        noise_range: tuple[int, int] | None = None,
        w_align: float | None = None,
        w_rec: float | None = None,
        noise_samples: int = 0,
        timeout_s: float | None = None,
    ) -> RewardResult:
        """Score one frame (H, W, 3) or a batch (N, H, W, 3) of uint8 RGB against `prompt`."""
        batch = as_frame_batch(frames)
        n = batch.shape[0]
        if seeds is not None and len(seeds) != n:
            raise ValueError(f"{len(seeds)} seeds for {n} frames")
        chunk = n if n == 1 else self._chunk_frames(batch[0].nbytes)
        responses = []
        for start in range(0, n, chunk):
            part = batch[start : start + chunk]
            part_seeds = None if seeds is None else seeds[start : start + chunk]
            request = build_request(
                part, prompt, part_seeds, noise_range, w_align, w_rec, noise_samples
            )
            responses.append(self.stub.Score(request, timeout=timeout_s or self.timeout_s))
        return join_results(responses)

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        """Block until the server's health check says SERVING."""
        from tadpole.health import wait_serving

        wait_serving(self.channel, SERVICE, timeout_s)

    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> RewardClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
