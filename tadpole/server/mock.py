"""`MockScorer`: a stand-in for the diffusion models, for CPU tests and batching benchmarks.

It has no model. Its fake noise predictions are cheap deterministic functions of each frame's
content (pooled to a 4 x 8 x 8 "latent"), of the change from the previous frame of its window
(the motion term: zero for windows of one frame, so images see none), of a pattern hashed from
the prompt, and of the window's seeded draws, and they go through the same reward math as the
real scorers. Frames whose pooled content looks like the prompt's pattern score higher. A
contrastive job gets a third fake prediction from its negative prompt's pattern, as the
diffusion scorers get a third UNet branch. `latency_s` sleeps once per `score` call to stand
in for a GPU forward pass, so batching gains can be measured on a CPU.

`MockVideoScorer()` is the same mock with AnimateDiff's linear noise schedule.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from tadpole.server.explain import attach_explanations, explain_draws, predicted_x0
from tadpole.server.reward import align_rec
from tadpole.server.scorer import (
    EncodeJob,
    FrameTerms,
    ScoreJob,
    ScorerInfo,
    contrastive_draws,
    draw_batch_noise,
    frame_index,
    scatter_draws,
    score_grouped,
    split_terms,
    window_draws,
)

MOCK_LATENT = (4, 8, 8)
"""Shape of the mock's per-frame "latent"."""

Schedule = Literal["scaled_linear", "linear"]


def _alphas_cumprod(num_train_timesteps: int = 1000, schedule: Schedule = "scaled_linear"):
    """Cumulative alpha products (T,): Stable Diffusion's scaled-linear or AnimateDiff's linear
    betas (0.00085 .. 0.012)."""
    if schedule == "linear":
        betas = torch.linspace(0.00085, 0.012, num_train_timesteps, dtype=torch.float64)
        return torch.cumprod(1.0 - betas, dim=0).float()
    betas = torch.linspace(0.00085**0.5, 0.012**0.5, num_train_timesteps) ** 2
    return torch.cumprod(1.0 - betas, dim=0)


def prompt_pattern(prompt: str) -> torch.Tensor:
    """A fixed (4, 8, 8) pattern in [-1, 1] per prompt (from a hash: stable across processes)."""
    seed = int.from_bytes(hashlib.sha256(prompt.encode()).digest()[:8], "little")
    gen = torch.Generator().manual_seed(seed)
    return torch.tanh(torch.randn(MOCK_LATENT, generator=gen))


def frame_latents(frames: np.ndarray) -> torch.Tensor:
    """(N, H, W, 3) uint8 -> (N, 4, 8, 8) in [-1, 1]: RGB pooled to 8 x 8, plus luminance."""
    x = (
        torch.from_numpy(np.require(frames, requirements=["C", "W"])).permute(0, 3, 1, 2).float()
    )  # (N,3,H,W)
    x = F.adaptive_avg_pool2d(x / 127.5 - 1.0, MOCK_LATENT[1:])  # (N, 3, 8, 8)
    return torch.cat([x, x.mean(dim=1, keepdim=True)], dim=1)  # (N, 4, 8, 8)


class MockScorer:
    """Deterministic fake noise predictions through the real reward math (no model).

    It explains too (`ScoreJob.explain`), synthetically: its "denoised predictions" are its
    pooled 8 x 8 fake latents, enlarged, and the explanation says it is synthetic.
    """

    explains = True
    """Whether `ScoreJob.explain` is served."""

    def __init__(
        self,
        *,
        latency_s: float = 0.0,
        num_train_timesteps: int = 1000,
        schedule: Schedule = "scaled_linear",
        kind: str = "mock",
        max_window: int = 32,
    ):
        self.latency_s = latency_s
        self.max_window = max_window
        self.latent_shape = MOCK_LATENT
        self.alphas_cumprod = _alphas_cumprod(num_train_timesteps, schedule)
        self.encoded_frames = 0
        """Frames encoded so far (benchmarks count them)."""
        self.info = ScorerInfo(
            kind=kind,
            model="mock",
            dtype="float32",
            device="cpu",
            resolution=MOCK_LATENT[1] * 8,
            prediction_type="epsilon",
            num_train_timesteps=num_train_timesteps,
        )

    def encode(self, jobs: Sequence[EncodeJob]) -> list[torch.Tensor]:
        """Pooled frames as latents (deterministic: the seeds are not needed)."""
        self.encoded_frames += sum(len(j.seeds) for j in jobs)
        return [frame_latents(j.frames) for j in jobs]

    def score(self, jobs: Sequence[ScoreJob]) -> list[FrameTerms]:
        """Fake eps_uncond/eps_cond for every draw of every window, then align/rec as for real."""
        started = time.perf_counter()
        terms = score_grouped(jobs, self._score_windows)
        if self.latency_s > 0:
            time.sleep(max(0.0, self.latency_s - (time.perf_counter() - started)))
        return terms

    """The same call, by the name video code used for windows of cached latents."""

    def _score_windows(self, jobs: list[ScoreJob]) -> list[FrameTerms]:
        """Jobs of one window length n."""
        t, eps, _ = draw_batch_noise(jobs, MOCK_LATENT, vae_sample=False)  # (M,), (M n, 4, 8, 8)
        z = torch.cat([window_draws(self._latents(j), j) for j in jobs])  # (M, n, 4, 8, 8)
        eps = eps.reshape(z.shape)  # (M, n, 4, 8, 8)
        motion = z - z.roll(1, dims=1)  # change from the previous frame (0 when n = 1)
        p = self._patterns(jobs, [j.prompt for j in jobs])  # (M, 1, 4, 8, 8)
        s = 0.1 * (1.0 - self.alphas_cumprod[t]).sqrt().reshape(-1, 1, 1, 1, 1)  # (M,1,1,1,1)
        jitter = 0.1 * eps.roll(1, dims=-1)  # seed-dependent, content-independent
        eps_uncond = eps + s * (z + jitter)
        eps_cond = eps + s * (0.5 * (z - p) + 0.25 * motion + jitter)
        align, rec = align_rec(eps.flatten(0, 1), eps_uncond.flatten(0, 1), eps_cond.flatten(0, 1))
        rec_negative = None
        idx = contrastive_draws(jobs)  # (M_neg,) window draws
        if len(idx):
            negatives = [j for j in jobs if j.contrastive]
            p_neg = self._patterns(negatives, [j.negative_prompt or "" for j in negatives])
            eps_neg = eps[idx] + s[idx] * (
                0.5 * (z[idx] - p_neg) + 0.25 * motion[idx] + jitter[idx]
            )
            _, rec_neg = align_rec(
                eps[idx].flatten(0, 1), eps_uncond[idx].flatten(0, 1), eps_neg.flatten(0, 1)
            )  # (M_neg n,)
            f = frame_index(idx, z.shape[1])  # (M_neg n,) their frame draws
            rec_negative = scatter_draws(rec_neg, f, len(align))
        terms = split_terms(jobs, align, rec, t, rec_negative)
        idx = explain_draws(jobs)  # (D,) draws of explained jobs (n = 1: one frame each)
        if not len(idx):
            return terms
        z0, e = z.flatten(0, 1)[idx], eps.flatten(0, 1)[idx]  # (D, 4, 8, 8)
        a = self.alphas_cumprod[t[idx]]  # (D,)
        x_t = a.sqrt().reshape(-1, 1, 1, 1) * z0 + (1 - a).sqrt().reshape(-1, 1, 1, 1) * e
        x0_cond = predicted_x0(x_t, eps_cond.flatten(0, 1)[idx], a)
        x0_uncond = predicted_x0(x_t, eps_uncond.flatten(0, 1)[idx], a)
        pixels = self._pixels(torch.cat([x_t, x0_cond, x0_uncond]))  # (3D, 3, 64, 64)
        return attach_explanations(jobs, terms, *pixels.chunk(3), synthetic=True)

    def _pixels(self, z: torch.Tensor) -> torch.Tensor:
        """The mock's "decoder": a latent's RGB channels (B, 3, 8, 8), enlarged to 64 x 64."""
        return F.interpolate(z[:, :3], size=(self.info.resolution,) * 2, mode="nearest")

    def _latents(self, job: ScoreJob) -> torch.Tensor:
        if job.latents is not None:
            return job.latents.float()
        assert job.frames is not None
        return frame_latents(job.frames)

    @staticmethod
    def _patterns(jobs: Sequence[ScoreJob], prompts: Sequence[str]) -> torch.Tensor:
        """Each job's prompt pattern repeated over its window draws: (sum of W K, 1, 4, 8, 8)."""
        return torch.cat(
            [
                prompt_pattern(p).expand(j.draws, 1, -1, -1, -1)
                for j, p in zip(jobs, prompts, strict=True)
            ]
        )


def MockVideoScorer(*, latency_s: float = 0.0, max_window: int = 32) -> MockScorer:
    """The mock for video windows: AnimateDiff's linear schedule, kind "video-mock"."""
    return MockScorer(
        latency_s=latency_s, schedule="linear", kind="video-mock", max_window=max_window
    )
