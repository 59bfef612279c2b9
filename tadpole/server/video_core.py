"""The video core: a video scorer behind two batchers (VAE, UNet), shared by every session, and
the session store; what a stream or a clip does with frames (decode, push, finish, score).
`tadpole.server.video_service` is its gRPC shell.
"""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Callable, Sequence
from concurrent import futures
from dataclasses import asdict
from typing import Any

import numpy as np
import torch

from tadpole.common.batcher import DynamicBatcher
from tadpole.common.seeds import VIDEO_NOISE_LEVELS, latent_seed, window_seed, window_timestep_seed
from tadpole.common.serve_config import ServeConfig, batch_invariant_setting
from tadpole.common.status import (
    InvalidRequest,
)
from tadpole.common.wire import WireError, decode_frames
from tadpole.server.requests import (
    Defaults,
    Limits,
    check_prompt,
    parse_reward_params,
)
from tadpole.server.scorer import FrameTerms, ScoreJob, ScorerInfo
from tadpole.server.video import (
    ClipScore,
    EncodeJob,
    VideoScorer,
    WindowJob,
    score_episode,
)
from tadpole.server.video_sessions import SessionParams, SessionStore, VideoSession, VideoStats
from tadpole.server.windows import ALIGNMENTS, Window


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
