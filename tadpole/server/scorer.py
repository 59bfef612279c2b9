"""One small interface for scoring frames, and what every implementation shares.

A `Scorer` takes a list of `ScoreJob`s (one per request, each a batch of frames with one
prompt) and returns one `FrameTerms` per job. The diffusion scorer, the mock scorer and the
remote client fit it, and the dynamic batcher hands a scorer many requests' jobs at once.

Per-frame randomness comes from the frame's own seed (`draw_frame_noise`), so a frame's
reward does not depend on what else shares its batch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

# The noise-level defaults live in tadpole.common (no torch there); re-exported here.
from tadpole.common.defaults import NOISE_RANGE_IMAGE as NOISE_RANGE_IMAGE
from tadpole.common.defaults import NOISE_RANGE_VIDEO as NOISE_RANGE_VIDEO
from tadpole.server.reward import (
    DEFAULT_VARIANT,
    VARIANTS,
    W_ALIGN,
    W_REC,
    PredictionType,
    RewardVariant,
    variant_reward,
)


@dataclass(frozen=True)
class ScoreJob:
    """One validated request: N frames, one prompt, a seed per frame."""

    frames: np.ndarray
    """(N, H, W, 3) uint8 RGB."""
    prompt: str
    seeds: np.ndarray
    """(N,) uint64, one per frame."""
    noise_range: tuple[int, int] = NOISE_RANGE_IMAGE
    """Integer timesteps are drawn from [low, high)."""
    w_align: float = W_ALIGN
    w_rec: float = W_REC
    noise_samples: int = 1
    """Noise draws per frame; the frame's terms are their mean."""
    variant: RewardVariant = DEFAULT_VARIANT
    """How align and rec become the reward (`tadpole.server.reward.variant_reward`)."""
    negative_prompt: str | None = None
    """The contrastive variant's other prompt; only that variant takes one."""
    timestep_seeds: np.ndarray | None = None
    """(W,) uint64, one per window: its K noise levels come from this seed instead of its seed
    in `seeds` (its source noise does not); windows that share one share their noise levels (one
    t per episode, as the authors' code draws it). None: from `seeds`."""

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(
                f"unknown reward variant {self.variant!r}; expected one of {', '.join(VARIANTS)}"
            )
        if self.contrastive and not self.negative_prompt:
            raise ValueError("the contrastive variant needs a negative_prompt")
        if not self.contrastive and self.negative_prompt:
            raise ValueError(
                f"negative_prompt is only used by the contrastive variant, not {self.variant!r}"
            )
        if self.timestep_seeds is not None and len(self.timestep_seeds) != len(self.seeds):
            raise ValueError(
                f"{len(self.timestep_seeds)} timestep seeds for {len(self.seeds)} seeds"
            )

    @property
    def n(self) -> int:
        """Number of frames."""
        return int(self.frames.shape[0])

    @property
    def contrastive(self) -> bool:
        """Whether the scorer must also predict the noise under the negative prompt."""
        return self.variant == "contrastive"


@dataclass(frozen=True)
class FrameTerms:
    """Per-frame results of one job, each (N,)."""

    reward: np.ndarray
    align: np.ndarray
    rec: np.ndarray
    timesteps: np.ndarray
    """Noise level of each frame's first draw."""
    rec_negative: np.ndarray | None = None
    """rec under the negative prompt, for the contrastive variant; None otherwise."""


@dataclass(frozen=True)
class ScorerInfo:
    """What a scorer is, for GetInfo and logs."""

    kind: str
    model: str
    dtype: str
    device: str
    resolution: int
    prediction_type: PredictionType
    num_train_timesteps: int


class Scorer(Protocol):
    """Scores batches of frames against prompts."""

    info: ScorerInfo

    def score(self, jobs: Sequence[ScoreJob]) -> list[FrameTerms]:
        """One FrameTerms per job, in order; all jobs may be computed in one model pass."""
        ...


@dataclass(frozen=True)
class FrameNoise:
    """A frame's random draws, all from its seed: K noise levels, K source noises, VAE noise."""

    timesteps: torch.Tensor
    """(K,) int64."""
    noise: torch.Tensor
    """(K, C, h, w) float32."""
    vae_noise: torch.Tensor | None
    """(C, h, w) float32, for sampling the VAE posterior; None when not asked for."""


def draw_frame_noise(
    seed: int,
    latent_shape: tuple[int, int, int],
    noise_range: tuple[int, int],
    noise_samples: int,
    *,
    vae_sample: bool,
) -> FrameNoise:
    """Draw one frame's randomness on the CPU from its seed alone.

    Order: VAE noise, then (t, eps) per draw. Draw k is the same whatever K is, so K = 1
    gives the first of K = 4's draws.
    """
    gen = torch.Generator(device="cpu").manual_seed(int(seed))
    vae_noise = torch.randn(latent_shape, generator=gen) if vae_sample else None
    low, high = noise_range
    ts, eps = [], []
    for _ in range(noise_samples):
        ts.append(torch.randint(low, high, (1,), generator=gen))
        eps.append(torch.randn(latent_shape, generator=gen))
    return FrameNoise(torch.cat(ts), torch.stack(eps), vae_noise)


def draw_timesteps(seed: int, noise_range: tuple[int, int], noise_samples: int) -> torch.Tensor:
    """K noise levels (K,) int64 in [low, high) from a timestep seed alone (draw k whatever K)."""
    gen = torch.Generator(device="cpu").manual_seed(int(seed))
    low, high = noise_range
    return torch.randint(low, high, (noise_samples,), generator=gen)


def draw_batch_noise(
    jobs: Sequence[ScoreJob], latent_shape: tuple[int, int, int], *, vae_sample: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Stack every frame's draws over all jobs: t (M,), eps (M, C, h, w), vae noise (F, C, h, w).

    F is the total number of frames and M = sum over frames of their noise_samples, frame-major.
    """
    ts, eps, vae = [], [], []
    for job in jobs:
        for i, seed in enumerate(job.seeds):
            d = draw_frame_noise(
                int(seed), latent_shape, job.noise_range, job.noise_samples, vae_sample=vae_sample
            )
            ts.append(
                d.timesteps  # t from the seed; with a timestep seed, t from that (eps unchanged)
                if job.timestep_seeds is None
                else draw_timesteps(int(job.timestep_seeds[i]), job.noise_range, job.noise_samples)
            )
            eps.append(d.noise)
            if d.vae_noise is not None:
                vae.append(d.vae_noise)
    return torch.cat(ts), torch.cat(eps), (torch.stack(vae) if vae_sample else None)


def contrastive_draws(jobs: Sequence[ScoreJob]) -> torch.Tensor:
    """Indices (M_neg,) into the flat frame-major draws of the draws whose job is contrastive."""
    index, start = [], 0
    for job in jobs:
        stop = start + job.n * job.noise_samples
        if job.contrastive:
            index.append(torch.arange(start, stop))
        start = stop
    return torch.cat(index) if index else torch.zeros(0, dtype=torch.int64)


def scatter_draws(values: torch.Tensor, index: torch.Tensor, m: int) -> torch.Tensor:
    """(M_neg,) values at `index` -> (M,), zero at the other draws (which no variant reads)."""
    out = torch.zeros(m, dtype=values.dtype, device=values.device)
    out[index.to(values.device)] = values
    return out


def split_terms(
    jobs: Sequence[ScoreJob],
    align: torch.Tensor,
    rec: torch.Tensor,
    timesteps: torch.Tensor,
    rec_negative: torch.Tensor | None = None,
) -> list[FrameTerms]:
    """Average each frame's K draws and cut the flat (M,) draws back into per-job results.

    `rec_negative` (M,) is read at the contrastive jobs' draws only; it may be None when no
    job is contrastive. Each job's reward is its own variant of the averaged terms.
    """
    out, start = [], 0
    for job in jobs:
        k = job.noise_samples
        stop = start + job.n * k
        a = align[start:stop].reshape(job.n, k).mean(dim=1)  # (N,)
        r = rec[start:stop].reshape(job.n, k).mean(dim=1)  # (N,)
        t = timesteps[start:stop].reshape(job.n, k)[:, 0]  # (N,)
        r_neg = None
        if job.contrastive:
            if rec_negative is None:
                raise ValueError("a contrastive job needs the scorer's rec_negative")
            r_neg = rec_negative[start:stop].reshape(job.n, k).mean(dim=1)  # (N,)
        reward = variant_reward(job.variant, a, r, r_neg, w_align=job.w_align, w_rec=job.w_rec)
        out.append(
            FrameTerms(
                reward=reward.float().cpu().numpy(),
                align=a.float().cpu().numpy(),
                rec=r.float().cpu().numpy(),
                timesteps=t.cpu().numpy().astype(np.int32),
                rec_negative=None if r_neg is None else r_neg.float().cpu().numpy(),
            )
        )
        start = stop
    return out
