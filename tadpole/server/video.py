"""Video-TADPoLe scoring (paper Section 3.2): windows of n frames through a text-to-video UNet.

A window of n consecutive frames is noised with ONE noise level and its own source noise,
scored in one UNet pass over [uncond; cond] (the negative prompt is the unconditional text),
and gives n per-frame (align, rec) terms, means per frame over C, H, W, through the same
`tadpole.server.reward` functions as images. Encoding and scoring are separate steps, so a
streaming session encodes each frame once and scores windows from its cached latents.

Seeds. Everything random comes from a session seed: frame k's VAE sample from
`frame_seed(seed, k)`, and the window [start, stop)'s noise level and source noise from
`window_seed(seed, stop)`. So streamed scoring, offline scoring of a recorded clip and a naive
re-encode of every window all give the same terms, whatever they are batched with.

Two scorers fit `VideoScorer`: `VideoDiffusionScorer` (diffusers AnimateDiff: an SD 1.5-class
pipeline plus a MotionAdapter, DDIM with linear betas) and `MockVideoScorer` (no model).
`make_tiny_video_model` writes a tiny random-weight AnimateDiff pipeline for offline tests.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from tadpole.common.defaults import MOTION_ADAPTER as MOTION_ADAPTER
from tadpole.common.defaults import UNCOND_PROMPT_VIDEO as UNCOND_PROMPT_VIDEO
from tadpole.common.defaults import VIDEO_BASE_MODEL as VIDEO_BASE_MODEL
from tadpole.server.models import DType, resolve_device, resolve_dtype, resolve_model_dir
from tadpole.server.reward import W_ALIGN, W_REC, PredictionType, align_rec, combine, to_epsilon
from tadpole.server.scorer import NOISE_RANGE_VIDEO, FrameTerms, ScorerInfo, draw_frame_noise
from tadpole.server.windows import SlidingWindowReward, Window, window_schedule

_FRAME_STREAM, _WINDOW_STREAM = 0, 1  # seed-derivation tags


# -- seeds and draws ---------------------------------------------------------------------------


def _derive(seed: int, stream: int, index: int) -> int:
    """A 64-bit seed for (session seed, stream, index), the same on every platform."""
    state = np.random.SeedSequence([int(seed), stream, int(index)]).generate_state(2, np.uint32)
    return int(state[0]) | (int(state[1]) << 32)


def frame_seed(seed: int, k: int) -> int:
    """Seed of frame k's VAE posterior sample, from the session seed."""
    return _derive(seed, _FRAME_STREAM, k)


def window_seed(seed: int, stop: int) -> int:
    """Seed of the window that ends before frame `stop`: its noise level and source noise."""
    return _derive(seed, _WINDOW_STREAM, stop)


def frame_seeds(seed: int, start: int, stop: int) -> np.ndarray:
    """(stop - start,) uint64 VAE seeds of frames start .. stop - 1."""
    return np.array([frame_seed(seed, k) for k in range(start, stop)], dtype=np.uint64)


def vae_noise(seed: int, latent_shape: tuple[int, int, int]) -> torch.Tensor:
    """(C, h, w) float32 noise for one frame's VAE posterior sample (the image path's draw)."""
    return torch.randn(latent_shape, generator=torch.Generator().manual_seed(int(seed)))


def draw_window_noise(
    seed: int, length: int, latent_shape: tuple[int, int, int], noise_range: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """One noise level (1,) int64 and source noise (length, C, h, w) for a window, from its seed.

    It is the image path's seeded draw (`draw_frame_noise`) of a (length * C, h, w) "frame".
    """
    c, h, w = latent_shape
    d = draw_frame_noise(seed, (length * c, h, w), noise_range, 1, vae_sample=False)
    return d.timesteps, d.noise.reshape(length, c, h, w)


# -- jobs and the interface --------------------------------------------------------------------


@dataclass(frozen=True)
class EncodeJob:
    """Frames to encode once into latents, a VAE seed per frame."""

    frames: np.ndarray
    """(N, H, W, 3) uint8 RGB."""
    seeds: np.ndarray
    """(N,) uint64."""


@dataclass(frozen=True)
class WindowJob:
    """One window to score: its frames' cached latents, one prompt, one seed."""

    latents: torch.Tensor
    """(n, C, h, w) scaled latents of n consecutive frames, oldest first."""
    prompt: str
    seed: int
    """The window's seed: its one noise level and its source noise."""
    noise_range: tuple[int, int] = NOISE_RANGE_VIDEO
    w_align: float = W_ALIGN
    w_rec: float = W_REC

    @property
    def n(self) -> int:
        """Frames in the window."""
        return int(self.latents.shape[0])


@dataclass(frozen=True)
class VideoJob:
    """One window given as frames (a clip): encoded, then scored like a WindowJob."""

    frames: np.ndarray
    """(n, H, W, 3) uint8 RGB."""
    frame_seeds: np.ndarray
    """(n,) uint64 VAE seeds."""
    prompt: str
    seed: int
    noise_range: tuple[int, int] = NOISE_RANGE_VIDEO
    w_align: float = W_ALIGN
    w_rec: float = W_REC


class VideoScorer(Protocol):
    """Encodes frames once, and scores windows of cached latents in batches."""

    info: ScorerInfo
    latent_shape: tuple[int, int, int]
    max_window: int
    """Most frames one window may hold (the motion module's sequence limit)."""

    def encode(self, jobs: Sequence[EncodeJob]) -> list[torch.Tensor]:
        """One (N, C, h, w) latent tensor per job; all jobs may share one VAE pass."""
        ...

    def score_windows(self, jobs: Sequence[WindowJob]) -> list[FrameTerms]:
        """One FrameTerms (n per-frame terms) per window; same-length windows share a pass."""
        ...


def score_clips(scorer: VideoScorer, jobs: Sequence[VideoJob]) -> list[FrameTerms]:
    """Encode each job's frames and score it as one window (the naive, re-encoding path)."""
    latents = scorer.encode([EncodeJob(j.frames, j.frame_seeds) for j in jobs])
    return scorer.score_windows(
        [
            WindowJob(z, j.prompt, j.seed, j.noise_range, j.w_align, j.w_rec)
            for z, j in zip(latents, jobs, strict=True)
        ]
    )


def _window_terms(jobs: Sequence[WindowJob], align, rec, t) -> list[FrameTerms]:
    """Cut flat per-frame (B*n,) terms of same-length windows back into one FrameTerms each."""
    out = []
    for i, job in enumerate(jobs):
        a = align[i * job.n : (i + 1) * job.n]  # (n,)
        r = rec[i * job.n : (i + 1) * job.n]  # (n,)
        out.append(
            FrameTerms(
                reward=combine(a, r, job.w_align, job.w_rec).float().cpu().numpy(),
                align=a.float().cpu().numpy(),
                rec=r.float().cpu().numpy(),
                timesteps=np.full(job.n, int(t[i]), np.int32),
            )
        )
    return out


def _by_length(jobs: Sequence[WindowJob]) -> dict[int, list[int]]:
    """Indices of the jobs of each window length (one UNet pass holds one length)."""
    groups: dict[int, list[int]] = {}
    for i, job in enumerate(jobs):
        groups.setdefault(job.n, []).append(i)
    return groups


def _draw_group(jobs: Sequence[WindowJob], latent_shape) -> tuple[torch.Tensor, torch.Tensor]:
    """Stacked draws of same-length windows: t (B,), eps (B, n, C, h, w)."""
    draws = [draw_window_noise(j.seed, j.n, latent_shape, j.noise_range) for j in jobs]
    return torch.cat([t for t, _ in draws]), torch.stack([e for _, e in draws])


# -- the AnimateDiff scorer --------------------------------------------------------------------


class VideoDiffusionScorer:
    """Scores windows with a frozen diffusers AnimateDiff setup, from local files only.

    `model` is an AnimateDiff pipeline folder (its unet/ is a UNetMotionModel) or an SD
    1.5-class base pipeline folder (or Hub id); a base needs `motion_adapter`, a MotionAdapter
    folder or Hub id (default: the paper's v1-5-2). The noise schedule is DDIM with linear
    betas, clip_sample=False, steps_offset=1, whatever scheduler the folder names.
    """

    def __init__(
        self,
        model: str = VIDEO_BASE_MODEL,
        *,
        motion_adapter: str | None = None,
        device: str = "auto",
        dtype: DType = "auto",
        uncond_prompt: str = UNCOND_PROMPT_VIDEO,
        vae_sample: bool = True,
        prompt_cache: int = 256,
        batch_invariant: bool | None = None,
    ):
        import diffusers
        import transformers
        from diffusers import AutoencoderKL

        from tadpole.server.diffusion import ClipTextEncoder, TextEmbeddings
        from tadpole.server.invariant import make_batch_invariant

        diffusers.utils.logging.disable_progress_bar()
        transformers.utils.logging.disable_progress_bar()
        self.device = resolve_device(device)
        self.dtype = resolve_dtype(dtype, self.device)
        self.vae_sample = vae_sample
        path = resolve_model_dir(
            model, required=("unet", "vae", "text_encoder", "tokenizer", "scheduler")
        )
        load = {"local_files_only": True, "torch_dtype": self.dtype}
        self.unet = _load_motion_unet(path, motion_adapter, load)
        self.vae = AutoencoderKL.from_pretrained(path, subfolder="vae", **load)
        self.scheduler = _video_scheduler(path)
        for module in (self.unet, self.vae):
            module.requires_grad_(False).eval().to(self.device)
            if module.dtype != self.dtype:  # from_unet2d builds in float32
                module.to(dtype=self.dtype)  # type: ignore[call-arg]
        if batch_invariant is None:  # on by default on the CPU, where it costs nothing
            batch_invariant = self.device.type == "cpu"
        if batch_invariant:
            _make_motion_unet_batch_invariant(self.unet)
            make_batch_invariant(self.vae)
        self.embed = TextEmbeddings(ClipTextEncoder(path, self.device, self.dtype), prompt_cache)
        self.uncond_prompt = uncond_prompt
        vae_scale = 2 ** (len(self.vae.config.block_out_channels) - 1)
        size = int(self.unet.config.sample_size)
        self.resolution = size * vae_scale
        self.latent_shape = (int(self.unet.config.in_channels), size, size)
        self.max_window = int(self.unet.config.get("motion_max_seq_length", 32))
        self.scaling_factor = float(self.vae.config.scaling_factor)
        self.prediction_type: PredictionType = self.scheduler.config.prediction_type
        self.alphas_cumprod = self.scheduler.alphas_cumprod.to(self.device, torch.float32)
        name = model if motion_adapter is None else f"{model} + {motion_adapter}"
        self.info = ScorerInfo(
            kind="video-diffusion",
            model=name,
            dtype=str(self.dtype).removeprefix("torch."),
            device=str(self.device),
            resolution=self.resolution,
            prediction_type=self.prediction_type,
            num_train_timesteps=int(self.scheduler.config.num_train_timesteps),
        )

    @torch.inference_mode()
    def encode(self, jobs: Sequence[EncodeJob]) -> list[torch.Tensor]:
        """Every job's frames in one VAE pass -> scaled latents, sampled with per-frame seeds."""
        from tadpole.server.diffusion import frames_to_pixels

        pixels = torch.cat(
            [frames_to_pixels(j.frames, self.resolution, self.device, self.dtype) for j in jobs]
        )  # (F, 3, R, R)
        dist = self.vae.encode(pixels).latent_dist
        z = dist.mean  # (F, C, h, w)
        if self.vae_sample:
            noise = torch.stack(
                [vae_noise(int(s), self.latent_shape) for j in jobs for s in j.seeds]
            )  # (F, C, h, w)
            z = z + dist.std * noise.to(self.device, z.dtype)
        z = z * self.scaling_factor
        return list(z.split([len(j.seeds) for j in jobs]))

    @torch.inference_mode()
    def predict_noise(
        self, x_t: torch.Tensor, t: torch.Tensor, cond: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One UNet pass over [uncond; cond] of B windows of n frames.

        x_t (B, n, C, h, w), t (B,), cond (B, L, D) -> (eps_uncond, eps_cond), each (B*n, C, h, w).
        """
        b, n = x_t.shape[:2]
        uncond = self.embed(self.uncond_prompt).expand(b, -1, -1)  # (B, L, D)
        text = torch.cat([uncond, cond]).repeat_interleave(n, dim=0)  # (2B*n, L, D)
        sample = torch.cat([x_t, x_t]).permute(0, 2, 1, 3, 4)  # (2B, C, n, h, w)
        out = self.unet(sample, torch.cat([t, t]), encoder_hidden_states=text).sample
        out = out.permute(0, 2, 1, 3, 4).reshape(2 * b * n, *x_t.shape[2:])  # (2B*n, C, h, w)
        pred_uncond, pred_cond = out.chunk(2)
        flat = x_t.reshape(b * n, *x_t.shape[2:])  # (B*n, C, h, w)
        a = self.alphas_cumprod[t.repeat_interleave(n)]  # (B*n,)
        return (
            to_epsilon(pred_uncond, flat, a, self.prediction_type),
            to_epsilon(pred_cond, flat, a, self.prediction_type),
        )

    @torch.inference_mode()
    def score_windows(self, jobs: Sequence[WindowJob]) -> list[FrameTerms]:
        """Windows of one length in one UNet pass each; n per-frame terms per window."""
        out: list[FrameTerms | None] = [None] * len(jobs)
        for n, idx in _by_length(jobs).items():
            group = [jobs[i] for i in idx]
            t, eps = _draw_group(group, self.latent_shape)  # (B,), (B, n, C, h, w)
            t = t.to(self.device)
            x0 = torch.stack([j.latents.to(self.device) for j in group])  # (B, n, C, h, w)
            eps = eps.to(self.device, x0.dtype)
            x_t = self.scheduler.add_noise(
                x0.flatten(0, 1), eps.flatten(0, 1), t.repeat_interleave(n)
            ).reshape(x0.shape)  # (B, n, C, h, w)
            cond = torch.stack([self.embed(j.prompt) for j in group])  # (B, L, D)
            eps_uncond, eps_cond = self.predict_noise(x_t, t, cond)
            align, rec = align_rec(eps.flatten(0, 1), eps_uncond, eps_cond)  # (B*n,), (B*n,)
            for i, terms in zip(idx, _window_terms(group, align, rec, t), strict=True):
                out[i] = terms
        return [terms for terms in out if terms is not None]


def _make_motion_unet_batch_invariant(unet) -> None:
    """`make_batch_invariant`, less the motion modules' projections.

    Those are called as `proj_in(input=...)` on 3-D inputs, which the batch-invariant Linear
    (2-D inputs only, positional argument) does not need and does not accept.
    """
    from diffusers.models.unets.unet_motion_model import AnimateDiffTransformer3D

    from tadpole.server.invariant import make_batch_invariant

    make_batch_invariant(unet)
    for m in unet.modules():
        if isinstance(m, AnimateDiffTransformer3D):
            for proj in (m.proj_in, m.proj_out):
                proj.__class__ = torch.nn.Linear


def _load_motion_unet(path: Path, motion_adapter: str | None, load: dict):
    """The folder's UNetMotionModel, or its 2-D UNet joined with a MotionAdapter."""
    from diffusers import MotionAdapter, UNet2DConditionModel, UNetMotionModel

    config = json.loads((path / "unet" / "config.json").read_text())
    if config.get("_class_name") == "UNetMotionModel":
        if motion_adapter is not None:
            raise ValueError(
                f"{path} is already an AnimateDiff pipeline (its unet has motion modules); "
                "do not pass a motion adapter"
            )
        return UNetMotionModel.from_pretrained(path, subfolder="unet", **load)
    adapter_dir = resolve_model_dir(motion_adapter or MOTION_ADAPTER, required=("config.json",))
    adapter = MotionAdapter.from_pretrained(adapter_dir, **load)
    base = UNet2DConditionModel.from_pretrained(path, subfolder="unet", **load)
    return UNetMotionModel.from_unet2d(base, adapter)


def _video_scheduler(path: Path):
    """AnimateDiff's DDIM: the folder's betas and prediction type on a linear schedule."""
    from diffusers import DDIMScheduler

    config = DDIMScheduler.load_config(path, subfolder="scheduler", local_files_only=True)
    return DDIMScheduler.from_config(
        config, beta_schedule="linear", clip_sample=False, steps_offset=1
    )


# -- the mock ----------------------------------------------------------------------------------


def _linear_alphas_cumprod(num_train_timesteps: int = 1000) -> torch.Tensor:
    """AnimateDiff's linear beta schedule (0.00085 .. 0.012), cumulative alpha products (T,)."""
    betas = torch.linspace(0.00085, 0.012, num_train_timesteps, dtype=torch.float64)
    return torch.cumprod(1.0 - betas, dim=0).float()


class MockVideoScorer:
    """A stand-in for the video model, for CPU tests and benchmarks: no model at all.

    Its "latents" are the image mock's pooled frames (4 x 8 x 8); its fake noise predictions
    depend on each frame's content, on the change from the previous frame of the window (so
    motion matters), on a pattern hashed from the prompt and on the window's seeded draws, and
    go through the real reward math. `latency_s` sleeps once per UNet-like pass.
    """

    def __init__(self, *, latency_s: float = 0.0, max_window: int = 32):
        from tadpole.server.mock import MOCK_LATENT

        self.latency_s = latency_s
        self.max_window = max_window
        self.latent_shape = MOCK_LATENT
        self.alphas_cumprod = _linear_alphas_cumprod()
        self.encoded_frames = 0
        """Frames encoded so far (benchmarks count them)."""
        self.info = ScorerInfo(
            kind="video-mock",
            model="mock",
            dtype="float32",
            device="cpu",
            resolution=MOCK_LATENT[1] * 8,
            prediction_type="epsilon",
            num_train_timesteps=1000,
        )

    def encode(self, jobs: Sequence[EncodeJob]) -> list[torch.Tensor]:
        """Pooled frames as latents (deterministic: the seeds are not needed)."""
        from tadpole.server.mock import frame_latents

        self.encoded_frames += sum(len(j.seeds) for j in jobs)
        return [frame_latents(j.frames) for j in jobs]

    def score_windows(self, jobs: Sequence[WindowJob]) -> list[FrameTerms]:
        """Fake eps_uncond/eps_cond per frame of each window, then align/rec as for real."""
        from tadpole.server.mock import prompt_pattern

        out: list[FrameTerms | None] = [None] * len(jobs)
        for idx in _by_length(jobs).values():
            started = time.perf_counter()
            group = [jobs[i] for i in idx]
            t, eps = _draw_group(group, self.latent_shape)  # (B,), (B, n, 4, 8, 8)
            z = torch.stack([j.latents.float() for j in group])  # (B, n, 4, 8, 8)
            motion = z - z.roll(1, dims=1)  # change from the previous frame (0 when n = 1)
            p = torch.stack([prompt_pattern(j.prompt) for j in group])[:, None]  # (B,1,4,8,8)
            s = 0.1 * (1.0 - self.alphas_cumprod[t]).sqrt().reshape(-1, 1, 1, 1, 1)
            jitter = 0.1 * eps.roll(1, dims=-1)
            eps_uncond = eps + s * (z + jitter)
            eps_cond = eps + s * (0.5 * (z - p) + 0.25 * motion + jitter)
            align, rec = align_rec(
                eps.flatten(0, 1), eps_uncond.flatten(0, 1), eps_cond.flatten(0, 1)
            )
            for i, terms in zip(idx, _window_terms(group, align, rec, t), strict=True):
                out[i] = terms
            if self.latency_s > 0:
                time.sleep(max(0.0, self.latency_s - (time.perf_counter() - started)))
        return [terms for terms in out if terms is not None]


# -- offline scoring of a recorded episode -----------------------------------------------------


@dataclass(frozen=True)
class ClipScore:
    """Per-step rewards of a whole recorded episode."""

    rewards: np.ndarray
    """(T,) float32."""
    windows: list[Window]
    """The windows scored, in order."""


def score_episode(
    scorer: VideoScorer,
    frames: np.ndarray,
    prompt: str,
    n: int,
    stride: int,
    seed: int,
    *,
    noise_range: tuple[int, int] = NOISE_RANGE_VIDEO,
    w_align: float = W_ALIGN,
    w_rec: float = W_REC,
    reencode: bool = False,
    max_windows_per_call: int = 64,
    encode_chunk: int = 32,
) -> ClipScore:
    """Score a recorded episode's frames (T, H, W, 3) with the sliding-window rule, offline.

    The same seed gives what a streaming session with that seed gives. Each frame is encoded
    once, unless `reencode` (the naive path: every window's frames are encoded afresh).
    """
    t_len = int(frames.shape[0])
    if t_len < 1:
        raise ValueError("an episode needs at least one frame")
    if n > scorer.max_window:
        raise ValueError(f"window size n={n} exceeds this model's limit of {scorer.max_window}")
    windows = window_schedule(t_len, n, stride)
    latents = None
    if not reencode:  # each frame once, in chunks
        starts = range(0, t_len, encode_chunk)
        chunks = [
            EncodeJob(
                frames[i : i + encode_chunk], frame_seeds(seed, i, min(t_len, i + encode_chunk))
            )
            for i in starts
        ]
        latents = torch.cat(scorer.encode(chunks))  # (T, C, h, w)
    terms: list[FrameTerms] = []
    for i in range(0, len(windows), max_windows_per_call):
        part = windows[i : i + max_windows_per_call]
        if latents is None:
            jobs = [
                VideoJob(
                    frames[w.start : w.stop],
                    frame_seeds(seed, w.start, w.stop),
                    prompt,
                    window_seed(seed, w.stop),
                    noise_range,
                    w_align,
                    w_rec,
                )
                for w in part
            ]
            terms += score_clips(scorer, jobs)
        else:
            terms += scorer.score_windows(
                [
                    WindowJob(
                        latents[w.start : w.stop],
                        prompt,
                        window_seed(seed, w.stop),
                        noise_range,
                        w_align,
                        w_rec,
                    )
                    for w in part
                ]
            )
    agg = SlidingWindowReward(n, stride, t_len, w_align=w_align, w_rec=w_rec)
    for _ in range(t_len):
        agg.add_frame()
    agg.end()
    for w, term in zip(windows, terms, strict=True):
        agg.add_terms(w, term.align, term.rec)
    agg.take_final()
    assert agg.done
    return ClipScore(agg.rewards().astype(np.float32), windows)


# -- the tiny offline model --------------------------------------------------------------------


def make_tiny_video_model(
    out_dir: str | Path,
    *,
    resolution: int = 64,
    seed: int = 0,
    base: str | Path | None = None,
) -> Path:
    """Write a tiny random-weight AnimateDiff pipeline folder to `out_dir`, offline, in seconds.

    Its base (VAE, byte-level CLIP text encoder, 2-D UNet) is `base`, a tiny SD folder, or a
    fresh `make_tiny_model(resolution=resolution, seed=seed)`; that base folder plus
    `out_dir/motion_adapter` loads to the same model. The motion adapter has tiny dims and
    random weights (from `seed`): its rewards mean nothing.
    """
    from tadpole.server.tiny import make_tiny_model

    if base is not None:
        return _write_tiny_video_model(Path(out_dir), Path(base), seed)
    with tempfile.TemporaryDirectory() as tmp:
        fresh = make_tiny_model(Path(tmp) / "base", resolution=resolution, seed=seed)
        return _write_tiny_video_model(Path(out_dir), fresh, seed)


def _write_tiny_video_model(out: Path, base: Path, seed: int) -> Path:
    """The base's parts plus a tiny MotionAdapter, saved as an AnimateDiff pipeline."""
    from diffusers import (
        AnimateDiffPipeline,
        AutoencoderKL,
        DDIMScheduler,
        MotionAdapter,
        UNet2DConditionModel,
    )
    from transformers import CLIPTextModel, CLIPTokenizer

    unet = UNet2DConditionModel.from_pretrained(base, subfolder="unet", local_files_only=True)
    torch.manual_seed(seed + 1)
    adapter = MotionAdapter(
        block_out_channels=tuple(unet.config.block_out_channels),
        motion_layers_per_block=unet.config.layers_per_block,
        motion_num_attention_heads=2,
        motion_norm_num_groups=8,
        motion_max_seq_length=32,
        use_motion_mid_block=True,
    )
    scheduler = DDIMScheduler.from_pretrained(
        base,
        subfolder="scheduler",
        beta_schedule="linear",
        clip_sample=False,
        local_files_only=True,
    )
    pipe = AnimateDiffPipeline(
        vae=AutoencoderKL.from_pretrained(base, subfolder="vae", local_files_only=True),
        text_encoder=CLIPTextModel.from_pretrained(
            base, subfolder="text_encoder", local_files_only=True
        ),
        tokenizer=CLIPTokenizer.from_pretrained(base, subfolder="tokenizer", local_files_only=True),
        unet=unet,
        motion_adapter=adapter,
        scheduler=scheduler,
    )
    pipe.save_pretrained(out, safe_serialization=True)  # type: ignore[attr-defined]
    return out
