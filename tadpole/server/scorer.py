"""One small interface for scoring frames and windows, and what every implementation shares.

A `Scorer` takes a list of `ScoreJob`s and returns one `FrameTerms` per job. A job is W
windows of n consecutive frames with one prompt and one set of reward parameters; an image
request is N windows of one frame (n = 1), a Video-TADPoLe window is one window of n. The
diffusion scorers (image and video), the mock scorer and the remote client fit it, and the
dynamic batcher hands a scorer many requests' jobs at once.

The noise plan. Everything random comes from seeds, drawn on the CPU, so a window's terms do
not depend on what else shares its batch:

- each window's seed gives its K noise levels and K source noises (`draw_frame_noise` of a
  (n C, h, w) "frame": draw k is the same whatever K is);
- each frame's VAE posterior sample comes from its own seed in `frame_seeds`; without them
  (the image plan, n = 1) from the window's seed, drawn before its noise levels;
- a job given as cached `latents` was sampled when it was encoded, and draws no VAE noise.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal, Protocol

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
    """One validated request: W windows of n frames (or their latents), one prompt, a seed per
    window, and the reward parameters. Images: n = 1, one seed per frame."""

    frames: np.ndarray | None
    """(W n, H, W, 3) uint8 RGB, windows in order; None when `latents` are given."""
    prompt: str
    seeds: np.ndarray
    """(W,) uint64, one per window: its noise levels and source noise (and, for the image
    plan, its frame's VAE sample)."""
    noise_range: tuple[int, int] = NOISE_RANGE_IMAGE
    """Integer timesteps are drawn from [low, high)."""
    w_align: float = W_ALIGN
    w_rec: float = W_REC
    noise_samples: int = 1
    """Noise draws per window; each frame's terms are their mean."""
    variant: RewardVariant = DEFAULT_VARIANT
    """How align and rec become the reward (`tadpole.server.reward.variant_reward`)."""
    negative_prompt: str | None = None
    """The contrastive variant's other prompt; only that variant takes one."""
    normalization: str = "symlog"
    """The pointwise f of each weighted term: symlog, direct or symexp (`reward.normalize_term`)."""
    timestep_seeds: np.ndarray | None = None
    """(W,) uint64, one per window: its K noise levels come from this seed instead of its seed
    in `seeds` (its source noise does not); windows that share one share their noise levels (one
    t per episode, as the authors' code draws it). None: from `seeds`."""
    window: int = 1
    """n: frames per window, scored together with one noise level."""
    frame_seeds: np.ndarray | None = None
    """(W n,) uint64 VAE seeds, one per frame; None: the image plan (needs n = 1)."""
    latents: torch.Tensor | None = None
    """(W n, C, h, w) scaled latents encoded earlier (`Scorer.encode`), instead of frames."""
    explain: bool = False
    """Also return each frame's `Explanation` (images, one draw per frame: n = 1, K = 1)."""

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
        if (self.frames is None) == (self.latents is None):
            raise ValueError("a job holds frames or latents, exactly one of them")
        if self.window < 1 or self.n % self.window:
            raise ValueError(f"{self.n} frames are not whole windows of {self.window}")
        if len(self.seeds) != self.windows:
            raise ValueError(f"{len(self.seeds)} seeds for {self.windows} windows")
        if self.frame_seeds is not None and len(self.frame_seeds) != self.n:
            raise ValueError(f"{len(self.frame_seeds)} frame seeds for {self.n} frames")
        if self.frames is not None and self.frame_seeds is None and self.window != 1:
            raise ValueError("windows of several frames need frame_seeds for their VAE samples")
        if self.explain and (self.window != 1 or self.noise_samples != 1 or self.frames is None):
            raise ValueError("an explained job holds frames, one draw each (n = 1, K = 1)")

    @classmethod
    def of_window(
        cls, latents: torch.Tensor, prompt: str, seed: int, *reward, **fields
    ) -> ScoreJob:
        """One window of cached latents (n, C, h, w) with its seed (a video session's).

        `reward` is (noise_range, w_align, w_rec), video defaults when left out; `fields` are
        ScoreJob's others (noise_samples, variant, negative_prompt, ...).
        """
        n = int(latents.shape[0])
        return cls._one_window(
            prompt, seed, *reward, frames=None, window=n, latents=latents, **fields
        )

    @classmethod
    def of_clip(
        cls, frames: np.ndarray, frame_seeds: np.ndarray, prompt: str, seed: int, *reward, **fields
    ) -> ScoreJob:
        """One window given as frames (n, H, W, 3), a VAE seed per frame and one window seed;
        the rest as `of_window`."""
        seeds = np.asarray(frame_seeds, np.uint64)
        n = int(frames.shape[0])
        return cls._one_window(
            prompt, seed, *reward, frames=frames, window=n, frame_seeds=seeds, **fields
        )

    @classmethod
    def _one_window(
        cls,
        prompt: str,
        seed: int,
        noise_range: tuple[int, int] = NOISE_RANGE_VIDEO,
        w_align: float = W_ALIGN,
        w_rec: float = W_REC,
        *,
        frames: np.ndarray | None,
        **fields: Any,
    ) -> ScoreJob:
        seeds = np.array([seed], np.uint64)
        return cls(frames, prompt, seeds, noise_range, w_align, w_rec, **fields)

    def split(self, windows: int) -> list[ScoreJob]:
        """This job in parts of at most `windows` windows each, in order (terms join back)."""
        if self.windows <= windows:
            return [self]
        n = self.window

        def cut(x: Any, i: int, per: int) -> Any:
            return None if x is None else x[i * per : (i + windows) * per]

        return [
            replace(
                self,
                frames=cut(self.frames, i, n),
                latents=cut(self.latents, i, n),
                seeds=cut(self.seeds, i, 1),
                frame_seeds=cut(self.frame_seeds, i, n),
                timestep_seeds=cut(self.timestep_seeds, i, 1),
            )
            for i in range(0, self.windows, windows)
        ]

    @property
    def n(self) -> int:
        """Number of frames (all windows)."""
        held = self.frames if self.frames is not None else self.latents
        assert held is not None
        return int(held.shape[0])

    @property
    def windows(self) -> int:
        """Number of windows."""
        return self.n // self.window

    @property
    def draws(self) -> int:
        """Window draws: windows x noise_samples."""
        return self.windows * self.noise_samples

    @property
    def contrastive(self) -> bool:
        """Whether the scorer must also predict the noise under the negative prompt."""
        return self.variant == "contrastive"


@dataclass(frozen=True)
class EncodeJob:
    """Frames to encode once into latents, a VAE seed per frame."""

    frames: np.ndarray
    """(N, H, W, 3) uint8 RGB."""
    seeds: np.ndarray
    """(N,) uint64."""


@dataclass(frozen=True)
class FrameTerms:
    """Per-frame results of one job, each (W n,), windows in order."""

    reward: np.ndarray
    align: np.ndarray
    rec: np.ndarray
    timesteps: np.ndarray
    """Noise level of each frame's window's first draw."""
    rec_negative: np.ndarray | None = None
    """rec under the negative prompt, for the contrastive variant; None otherwise."""
    explanation: Explanation | None = None
    """What the reward compared, for jobs that asked (`ScoreJob.explain`); None otherwise."""


@dataclass(frozen=True)
class Explanation:
    """Per frame of an explained job, at its draw's noise level: the noised input, the model's
    denoised predictions with and without the prompt (decoded to pixels, R x R), and where the
    prompt changed the prediction."""

    noised: np.ndarray
    """(N, R, R, 3) uint8: x_t, decoded."""
    cond: np.ndarray
    """(N, R, R, 3) uint8: the denoised prediction x0 under the prompt, decoded."""
    uncond: np.ndarray
    """(N, R, R, 3) uint8: the denoised prediction x0 under the unconditional prompt, decoded."""
    difference: np.ndarray
    """(N, R, R) float32 in [0, 1]: mean over RGB of |cond - uncond|, pixels in [0, 1]."""
    synthetic: bool = False
    """True when no model made it (the mock scorer's pooled 8 x 8 fake predictions)."""


@dataclass(frozen=True)
class ScorerInfo:
    """What a scorer is, for GetInfo and logs."""

    kind: str
    model: str
    dtype: str
    device: str
    resolution: int
    prediction_type: PredictionType | Literal["none"]
    """How the model's output becomes a noise prediction; "none" for scorers without noise
    (CLIP)."""
    num_train_timesteps: int


class Scorer(Protocol):
    """Scores jobs of frames or windows against prompts."""

    info: ScorerInfo

    def score(self, jobs: Sequence[ScoreJob]) -> list[FrameTerms]:
        """One FrameTerms per job, in order; all jobs may be computed in one model pass."""
        ...


class VideoScorer(Scorer, Protocol):
    """A scorer that also encodes frames once, so windows can be scored from cached latents."""

    latent_shape: tuple[int, int, int]
    max_window: int
    """Most frames one window may hold (the motion module's sequence limit)."""

    def encode(self, jobs: Sequence[EncodeJob]) -> list[torch.Tensor]:
        """One (N, C, h, w) latent tensor per job; all jobs may share one VAE pass."""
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
    """Draw one frame's (or window's) randomness on the CPU from its seed alone.

    Order: VAE noise, then (t, eps) per draw. Draw k is the same whatever K is, so K = 1
    gives the first of K = 4's draws. K = 0 draws the VAE noise only.
    """
    gen = torch.Generator(device="cpu").manual_seed(int(seed))
    vae_noise = torch.randn(latent_shape, generator=gen) if vae_sample else None
    low, high = noise_range
    ts, eps = [], []
    for _ in range(noise_samples):
        ts.append(torch.randint(low, high, (1,), generator=gen))
        eps.append(torch.randn(latent_shape, generator=gen))
    if not ts:
        none = torch.zeros(0, *latent_shape)
        return FrameNoise(torch.zeros(0, dtype=torch.int64), none, vae_noise)
    return FrameNoise(torch.cat(ts), torch.stack(eps), vae_noise)


def draw_timesteps(seed: int, noise_range: tuple[int, int], noise_samples: int) -> torch.Tensor:
    """K noise levels (K,) int64 in [low, high) from a timestep seed alone (draw k whatever K)."""
    gen = torch.Generator(device="cpu").manual_seed(int(seed))
    low, high = noise_range
    return torch.randint(low, high, (noise_samples,), generator=gen)


def posterior_noise(seed: int, latent_shape: tuple[int, int, int]) -> torch.Tensor:
    """(C, h, w): a frame's VAE posterior noise from its own seed (draw_frame_noise's first)."""
    noise = draw_frame_noise(seed, latent_shape, (0, 1), 0, vae_sample=True).vae_noise
    assert noise is not None
    return noise


def draw_batch_noise(
    jobs: Sequence[ScoreJob], latent_shape: tuple[int, int, int], *, vae_sample: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Every job's seeded draws: t (M,), eps (M n, C, h, w), VAE noise (F, C, h, w) or None.

    M counts window draws (windows x K, window-major), eps is their frames in order, and F the
    frames of the jobs given as frames (VAE noise only when `vae_sample`).
    """
    c, h, w = latent_shape
    ts, eps, vae = [], [], []
    for job in jobs:
        n, k = job.window, job.noise_samples
        image_plan = job.frame_seeds is None and job.latents is None
        if job.frames is not None and job.frame_seeds is not None and vae_sample:
            vae += [posterior_noise(int(fs), latent_shape) for fs in job.frame_seeds]
        for i, seed in enumerate(job.seeds):
            d = draw_frame_noise(
                int(seed), (n * c, h, w), job.noise_range, k, vae_sample=vae_sample and image_plan
            )
            ts.append(
                d.timesteps  # t from the seed; with a timestep seed, t from that (eps unchanged)
                if job.timestep_seeds is None
                else draw_timesteps(int(job.timestep_seeds[i]), job.noise_range, job.noise_samples)
            )
            eps.append(d.noise.reshape(k * n, c, h, w))  # (K n, C, h, w)
            if d.vae_noise is not None:
                vae.append(d.vae_noise)
    return torch.cat(ts), torch.cat(eps), (torch.stack(vae) if vae else None)


def contrastive_draws(jobs: Sequence[ScoreJob]) -> torch.Tensor:
    """Indices (M_neg,) into the flat window draws of the draws whose job is contrastive."""
    index, start = [], 0
    for job in jobs:
        stop = start + job.draws
        if job.contrastive:
            index.append(torch.arange(start, stop))
        start = stop
    return torch.cat(index) if index else torch.zeros(0, dtype=torch.int64)


def frame_index(draws: torch.Tensor, n: int) -> torch.Tensor:
    """Window-draw indices (D,) -> the indices (D n,) of their frames in the flat frame draws."""
    if n == 1:
        return draws
    return (draws[:, None] * n + torch.arange(n, device=draws.device)).reshape(-1)


def scatter_draws(values: torch.Tensor, index: torch.Tensor, m: int) -> torch.Tensor:
    """(M_neg,) values at `index` -> (M,), zero at the other draws (which no variant reads)."""
    out = torch.zeros(m, dtype=values.dtype, device=values.device)
    out[index.to(values.device)] = values
    return out


def _window_mean(x: torch.Tensor, w: int, k: int, n: int) -> torch.Tensor:
    """(W K n,) frame draws -> (W n,): each frame's mean over its window's K draws."""
    if n == 1:
        return x.reshape(w, k).mean(dim=1)  # (W,)
    return x.reshape(w, k, n).mean(dim=1).reshape(-1)  # (W n,)


def split_terms(
    jobs: Sequence[ScoreJob],
    align: torch.Tensor,
    rec: torch.Tensor,
    timesteps: torch.Tensor,
    rec_negative: torch.Tensor | None = None,
) -> list[FrameTerms]:
    """Average each window's K draws and cut the flat frame draws back into per-job results.

    `align`, `rec` and `rec_negative` are (M n,) frame draws, `timesteps` (M,) window draws.
    `rec_negative` is read at the contrastive jobs' draws only; it may be None when no job is
    contrastive. Each job's reward is its own variant of the averaged terms.
    """
    out, start, t_start = [], 0, 0
    for job in jobs:
        w, k, n = job.windows, job.noise_samples, job.window
        stop, t_stop = start + job.draws * n, t_start + job.draws

        a, r = _window_mean(align[start:stop], w, k, n), _window_mean(rec[start:stop], w, k, n)
        t = timesteps[t_start:t_stop].reshape(w, k)[:, 0].repeat_interleave(n)  # (W n,)
        r_neg = None
        if job.contrastive:
            if rec_negative is None:
                raise ValueError("a contrastive job needs the scorer's rec_negative")
            r_neg = _window_mean(rec_negative[start:stop], w, k, n)
        reward = variant_reward(
            job.variant, a, r, r_neg, w_align=job.w_align, w_rec=job.w_rec,
            normalization=job.normalization,
        )  # fmt: skip
        out.append(
            FrameTerms(
                reward=reward.float().cpu().numpy(),
                align=a.float().cpu().numpy(),
                rec=r.float().cpu().numpy(),
                timesteps=t.cpu().numpy().astype(np.int32),
                rec_negative=None if r_neg is None else r_neg.float().cpu().numpy(),
            )
        )
        start, t_start = stop, t_stop
    return out


def window_draws(latents: torch.Tensor, job: ScoreJob) -> torch.Tensor:
    """A job's latents (W n, C, h, w) -> one copy per draw: (W K, n, C, h, w), window-major."""
    w, k, n = job.windows, job.noise_samples, job.window
    z = latents.reshape(w, 1, n, *latents.shape[1:])  # (W, 1, n, C, h, w)
    return z.expand(w, k, *z.shape[2:]).reshape(w * k, n, *latents.shape[1:])


def by_window(jobs: Sequence[ScoreJob]) -> dict[int, list[int]]:
    """Indices of the jobs of each window length (one model pass holds one length)."""
    groups: dict[int, list[int]] = {}
    for i, job in enumerate(jobs):
        groups.setdefault(job.window, []).append(i)
    return groups


def score_grouped(
    jobs: Sequence[ScoreJob], score_group: Callable[[list[ScoreJob]], list[FrameTerms]]
) -> list[FrameTerms]:
    """`score_group` once per window length (one model pass each); the results in job order."""
    groups = by_window(jobs)
    if len(groups) == 1:
        return score_group(list(jobs))
    out: list[FrameTerms | None] = [None] * len(jobs)
    for idx in groups.values():
        for i, terms in zip(idx, score_group([jobs[i] for i in idx]), strict=True):
            out[i] = terms
    return [terms for terms in out if terms is not None]
