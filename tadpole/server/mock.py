"""`MockScorer`: a stand-in for the diffusion model, for CPU tests and batching benchmarks.

It has no model. Its fake noise predictions are cheap deterministic functions of the frame's
content (pooled to a 4 x 8 x 8 "latent"), a pattern hashed from the prompt, and the frame's
seeded draws, and they go through the same reward math as the real scorer. Frames whose
pooled content looks like the prompt's pattern score higher. A contrastive job gets a third
fake prediction from its negative prompt's pattern, as the diffusion scorer gets a third UNet
branch. `latency_s` sleeps once per batch to stand in for a GPU forward pass, so batching gains
can be measured on a CPU.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from tadpole.server.reward import align_rec
from tadpole.server.scorer import (
    FrameTerms,
    ScoreJob,
    ScorerInfo,
    contrastive_draws,
    draw_batch_noise,
    scatter_draws,
    split_terms,
)

MOCK_LATENT = (4, 8, 8)
"""Shape of the mock's per-frame "latent"."""


def _alphas_cumprod(num_train_timesteps: int = 1000) -> torch.Tensor:
    """Stable Diffusion's scaled-linear schedule, cumulative alpha products (T,)."""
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
    """Deterministic fake noise predictions through the real reward math (no model)."""

    def __init__(self, *, latency_s: float = 0.0, num_train_timesteps: int = 1000):
        self.latency_s = latency_s
        self.alphas_cumprod = _alphas_cumprod(num_train_timesteps)
        self.info = ScorerInfo(
            kind="mock",
            model="mock",
            dtype="float32",
            device="cpu",
            resolution=MOCK_LATENT[1] * 8,
            prediction_type="epsilon",
            num_train_timesteps=num_train_timesteps,
        )

    def score(self, jobs: Sequence[ScoreJob]) -> list[FrameTerms]:
        """Fake eps_uncond/eps_cond for every draw of every job, then align/rec as for real."""
        started = time.perf_counter()
        t, eps, _ = draw_batch_noise(jobs, MOCK_LATENT, vae_sample=False)  # (M,), (M, 4, 8, 8)
        z = torch.cat(
            [frame_latents(j.frames).repeat_interleave(j.noise_samples, dim=0) for j in jobs]
        )  # (M, 4, 8, 8)
        p = self._patterns(jobs, [j.prompt for j in jobs])  # (M, 4, 8, 8)
        s = 0.1 * (1.0 - self.alphas_cumprod[t]).sqrt().reshape(-1, 1, 1, 1)  # (M, 1, 1, 1)
        jitter = 0.1 * eps.roll(1, dims=-1)  # seed-dependent, content-independent
        eps_uncond = eps + s * (z + jitter)
        eps_cond = eps + s * (0.5 * (z - p) + jitter)
        align, rec = align_rec(eps, eps_uncond, eps_cond)
        rec_negative = None
        idx = contrastive_draws(jobs)
        if len(idx):
            negatives = [j for j in jobs if j.contrastive]
            p_neg = self._patterns(negatives, [j.negative_prompt or "" for j in negatives])
            eps_neg = eps[idx] + s[idx] * (0.5 * (z[idx] - p_neg) + jitter[idx])
            _, rec_neg = align_rec(eps[idx], eps_uncond[idx], eps_neg)  # (M_neg,)
            rec_negative = scatter_draws(rec_neg, idx, len(t))
        terms = split_terms(jobs, align, rec, t, rec_negative)
        if self.latency_s > 0:
            time.sleep(max(0.0, self.latency_s - (time.perf_counter() - started)))
        return terms

    @staticmethod
    def _patterns(jobs: Sequence[ScoreJob], prompts: Sequence[str]) -> torch.Tensor:
        """Each job's prompt pattern repeated over its draws: (sum of n * K, 4, 8, 8)."""
        return torch.cat(
            [
                prompt_pattern(p).expand(j.n * j.noise_samples, -1, -1, -1)
                for j, p in zip(jobs, prompts, strict=True)
            ]
        )
