"""Video-TADPoLe scoring (paper Section 3.2): windows of n frames through a text-to-video UNet.

A window of n consecutive frames is noised with ONE noise level (per noise draw) and its own
source noise, scored in one UNet pass over [uncond; cond] (AnimateDiff's negative prompt is
the unconditional text; the contrastive variant adds a [negative] branch), and gives n
per-frame terms. It is the image path's scoring core (`tadpole.server.diffusion.
FrozenDiffusion`, `tadpole.server.scorer.ScoreJob`) with a motion UNet: a window is a
`ScoreJob` with `window = n`, so every reward variant and noise_samples apply to video too.
Encoding and scoring are separate steps, so a streaming session encodes each frame once and
scores windows from its cached latents.

Seeds. Everything random comes from a session seed (`tadpole.common.seeds`): frame k's VAE
sample from `latent_seed(seed, k)`, the window [start, stop)'s source noise from
`window_seed(seed, stop)`, and the noise level t of every window from one
`session_timestep_seed(seed)` (noise_level "episode", the authors' draw: one t per episode), or
from each window's own seed (noise_level "window"). So streamed scoring, offline scoring of a
recorded clip and a naive re-encode of every window all give the same terms, whatever they are
batched with.

Two scorers fit `VideoScorer`: `VideoDiffusionScorer` (diffusers AnimateDiff: an SD 1.5-class
pipeline plus a MotionAdapter, DDIM with linear betas) and `MockVideoScorer` (the one mock,
`tadpole.server.mock`, on a linear schedule).
`make_tiny_video_model` writes a tiny random-weight AnimateDiff pipeline for offline tests.
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from tadpole.common.defaults import MOTION_ADAPTER as MOTION_ADAPTER
from tadpole.common.defaults import UNCOND_PROMPT_VIDEO as UNCOND_PROMPT_VIDEO
from tadpole.common.defaults import VIDEO_BASE_MODEL as VIDEO_BASE_MODEL
from tadpole.common.seeds import latent_seeds, window_seed, window_timestep_seed
from tadpole.server.diffusion import FrozenDiffusion
from tadpole.server.mock import MockVideoScorer as MockVideoScorer
from tadpole.server.model_parts import ClipTextEncoder
from tadpole.server.models import (
    DType,
    load_part,
    resolve_model_dir,
)
from tadpole.server.reward import DEFAULT_VARIANT, W_ALIGN, W_REC, RewardVariant
from tadpole.server.scorer import NOISE_RANGE_VIDEO, FrameTerms, ScoreJob, VideoScorer
from tadpole.server.scorer import EncodeJob as EncodeJob
from tadpole.server.windows import Alignment, SlidingWindowReward, Window, window_schedule

# -- jobs ------------------------------------------------------------------------------------

WindowJob = ScoreJob.of_window
"""One window of cached latents (n, C, h, w), a prompt and the window's seed: a ScoreJob."""
VideoJob = ScoreJob.of_clip
"""One window given as frames (a clip), a VAE seed per frame and the window's seed."""


def score_clips(scorer: VideoScorer, jobs: Sequence[ScoreJob]) -> list[FrameTerms]:
    """Score windows given as frames, each encoded afresh (the naive, re-encoding path)."""
    return scorer.score(jobs)


# -- the AnimateDiff scorer --------------------------------------------------------------------


class VideoDiffusionScorer(FrozenDiffusion):
    """Scores windows with a frozen diffusers AnimateDiff setup, from local files only.

    `model` is an AnimateDiff pipeline folder (its unet/ is a UNetMotionModel) or an SD
    1.5-class base pipeline folder (or Hub id); a base needs `motion_adapter`, a MotionAdapter
    folder or Hub id (default: the paper's v1-5-2). The noise schedule is DDIM with linear
    betas, clip_sample=False, steps_offset=1, whatever scheduler the folder names. Everything
    but the UNet call is `FrozenDiffusion`'s, as for images.
    """

    kind = "video-diffusion"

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
        from diffusers import AutoencoderKL

        self._place(device, dtype)
        path = resolve_model_dir(
            model, required=("unet", "vae", "text_encoder", "tokenizer", "scheduler")
        )
        unet = _load_motion_unet(path, motion_adapter, self.dtype)
        self._assemble(
            model if motion_adapter is None else f"{model} + {motion_adapter}",
            unet,
            load_part(AutoencoderKL, path, "vae", self.dtype),
            _video_scheduler(path),
            ClipTextEncoder(path, self.device, self.dtype),
            uncond_prompt=uncond_prompt,
            vae_sample=vae_sample,
            prompt_cache=prompt_cache,
            batch_invariant=batch_invariant,
        )
        self.max_window = int(unet.config.get("motion_max_seq_length", 32))

    def _unet(self, x: torch.Tensor, t: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """A motion UNet sees each window as a video: (B, n, C, h, w) -> (B n, C, h, w)."""
        b, n = x.shape[:2]
        sample = x.permute(0, 2, 1, 3, 4)  # (B, C, n, h, w)
        text = states.repeat_interleave(n, dim=0)  # (B n, L, D)
        out = self.unet(sample, t, encoder_hidden_states=text).sample  # (B, C, n, h, w)
        return out.permute(0, 2, 1, 3, 4).reshape(b * n, *x.shape[2:])  # (B n, C, h, w)


def _load_motion_unet(path: Path, motion_adapter: str | None, dtype: torch.dtype):
    """The folder's UNetMotionModel, or its 2-D UNet joined with a MotionAdapter."""
    from diffusers import MotionAdapter, UNet2DConditionModel, UNetMotionModel

    config = json.loads((path / "unet" / "config.json").read_text())
    if config.get("_class_name") == "UNetMotionModel":
        if motion_adapter is not None:
            raise ValueError(
                f"{path} is already an AnimateDiff pipeline (its unet has motion modules); "
                "do not pass a motion adapter"
            )
        return load_part(UNetMotionModel, path, "unet", dtype)
    adapter_dir = resolve_model_dir(motion_adapter or MOTION_ADAPTER, required=("config.json",))
    adapter = load_part(MotionAdapter, adapter_dir, None, dtype)
    base = load_part(UNet2DConditionModel, path, "unet", dtype)
    return UNetMotionModel.from_unet2d(base, adapter)


def _video_scheduler(path: Path):
    """AnimateDiff's DDIM: the folder's betas and prediction type on a linear schedule."""
    from diffusers import DDIMScheduler

    config = DDIMScheduler.load_config(path, subfolder="scheduler", local_files_only=True)
    return DDIMScheduler.from_config(
        config, beta_schedule="linear", clip_sample=False, steps_offset=1
    )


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
    noise_samples: int = 1,
    variant: RewardVariant = DEFAULT_VARIANT,
    negative_prompt: str | None = None,
    normalization: str = "symlog",
    alignment: Alignment = "step",
    noise_level: str = "episode",
    reencode: bool = False,
    max_windows_per_call: int = 64,
    encode_chunk: int = 32,
) -> ClipScore:
    """Score a recorded episode's frames (F, H, W, 3) with the sliding-window rule, offline.

    The same seed and parameters give what a streaming session with them gives. `alignment`
    "reset" takes the reset frame o_0 first (F = T + 1 frames for T steps); the default,
    "step", is what a stream that names no alignment gets. Each frame is encoded once, unless
    `reencode` (the naive path: every window's frames are encoded afresh). `noise_level`
    "episode" scores every window at one t (the session's), "window" draws t per window.
    """
    t_len = int(frames.shape[0])
    if t_len < 1:
        raise ValueError("an episode needs at least one frame")
    if n > scorer.max_window:
        raise ValueError(f"window size n={n} exceeds this model's limit of {scorer.max_window}")
    t_seed = window_timestep_seed(seed, noise_level)
    params = {
        "noise_samples": noise_samples,
        "variant": variant,
        "negative_prompt": negative_prompt,
        "normalization": normalization,
        "timestep_seeds": None if t_seed is None else np.array([t_seed], np.uint64),
    }
    windows = window_schedule(t_len, n, stride)
    latents = None
    if not reencode:  # each frame once, in chunks
        starts = range(0, t_len, encode_chunk)
        chunks = [
            EncodeJob(
                frames[i : i + encode_chunk], latent_seeds(seed, i, min(t_len, i + encode_chunk))
            )
            for i in starts
        ]
        latents = torch.cat(scorer.encode(chunks))  # (F, C, h, w)
    jobs = [
        VideoJob(
            frames[w.start : w.stop],
            latent_seeds(seed, w.start, w.stop),
            prompt,
            window_seed(seed, w.stop),
            noise_range,
            w_align,
            w_rec,
            **params,
        )
        if latents is None
        else WindowJob(
            latents[w.start : w.stop],
            prompt,
            window_seed(seed, w.stop),
            noise_range,
            w_align,
            w_rec,
            **params,
        )
        for w in windows
    ]
    terms: list[FrameTerms] = []
    for i in range(0, len(jobs), max_windows_per_call):
        terms += scorer.score(jobs[i : i + max_windows_per_call])
    agg = SlidingWindowReward(
        n,
        stride,
        t_len - (1 if alignment == "reset" else 0) or None,
        w_align=w_align,
        w_rec=w_rec,
        variant=variant,
        alignment=alignment,
        normalization=normalization,
    )
    for _ in range(t_len):
        agg.add_frame()
    agg.end()
    for w, term in zip(windows, terms, strict=True):
        agg.add_terms(w, term.align, term.rec, term.rec_negative)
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
