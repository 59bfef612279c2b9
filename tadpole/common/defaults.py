"""The paper's defaults that configs, clients and the server share (no heavy imports here)."""

from __future__ import annotations

from typing import Literal

RewardVariant = Literal["paper", "rec", "contrastive"]
VARIANTS: tuple[RewardVariant, ...] = ("paper", "rec", "contrastive")
"""Every reward variant; the first is the default."""
DEFAULT_VARIANT: RewardVariant = "paper"

TermNormalization = Literal["symlog", "direct", "symexp"]
"""The reward server's pointwise normalisation f of each weighted term (`server.reward`)."""
DEFAULT_NORMALIZATION: TermNormalization = "symlog"
RunNormalization = Literal["none", "minmax", "standardize"]
"""The learner's empirical normalisation over a run's statistics (`common.normalization`)."""

W_ALIGN = 2000.0
"""Default weight of the alignment term (paper: w1)."""
W_REC = 200.0
"""Default weight of the reconstruction term (paper: w2)."""

NOISE_RANGE_IMAGE = (400, 500)
"""Default noise-level range [low, high) for image goal tasks (paper; Meta-World too)."""
NOISE_RANGE_VIDEO = (500, 600)
"""Noise-level range for Video-TADPoLe."""

IMAGE_MODEL = "stabilityai/stable-diffusion-2-1-base"
"""The default image model (Hub id, loaded from the local cache only)."""
UNCOND_PROMPT_VIDEO = "bad quality, worse quality"
"""AnimateDiff's negative prompt, the unconditional text of Video-TADPoLe."""
VIDEO_BASE_MODEL = "stable-diffusion-v1-5/stable-diffusion-v1-5"
"""The default SD 1.5-class base pipeline (Hub id, loaded from the local cache only)."""
MOTION_ADAPTER = "guoyww/animatediff-motion-adapter-v1-5-2"
"""The default AnimateDiff motion adapter (paper: AnimateDiff v2 on SD 1.5)."""

CLIP_MODEL = "laion/CLIP-ViT-g-14-laion2B-s34B-b88K"
"""VLM-RM's CLIP (OpenCLIP ViT-g-14 laion2b_s34b_b88k) as transformers loads it (clip scorer)."""
