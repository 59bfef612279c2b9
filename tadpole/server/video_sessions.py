"""The video service's sessions: a validated start (`SessionParams`), one episode's state
(`VideoSession`), the bounded store that opens, touches and reaps them, and the counters.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import torch

from tadpole.common.status import (
    SessionLimit,
)
from tadpole.server.reward import DEFAULT_VARIANT, RewardVariant
from tadpole.server.windows import Alignment, SlidingWindowReward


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
