"""A tiny, randomly initialised Stable-Diffusion-format pipeline, built offline.

It loads through exactly the `DiffusionScorer` path (a diffusers folder with model_index.json,
unet/, vae/, text_encoder/, tokenizer/, scheduler/), so tests exercise the real loading and
scoring code without weights or network. Its rewards mean nothing: the weights are random.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from tadpole.server.reward import PredictionType

TINY_RESOLUTION = 64
"""Pixels per side of the tiny model's input (latent 8x8 with the 8x VAE)."""

ModelSize = Literal["tiny", "real-width"]
"""tiny: narrow layers (fast; hides what only real widths show). real-width: SD 2.1's widths
in its first two levels (block channels 320, 640; feed-forward 1280 -> 5120 -> 1280 and
2560 -> 640; 64-wide attention heads, 5 and 10 of them; cross-attention dim 1024; a 1024-wide
CLIP text layer; a VAE at half SD's widths), one layer per block: 109M UNet parameters
instead of 865M, so CPU tests can run it."""


def _byte_chars() -> list[str]:
    """The 256 printable stand-ins byte-level BPE uses for the bytes 0..255 (GPT-2's table)."""
    printable = [*range(ord("!"), ord("~") + 1), *range(ord("¡"), ord("¬") + 1)]
    printable += list(range(ord("®"), ord("ÿ") + 1))
    chars, extra = {}, 0
    for b in range(256):
        if b in printable:
            chars[b] = chr(b)
        else:
            chars[b] = chr(256 + extra)
            extra += 1
    return [chars[b] for b in range(256)]


def _byte_level_vocab() -> dict[str, int]:
    """A CLIP byte-level BPE vocabulary with no merges: every byte, alone or word-final."""
    chars = _byte_chars()
    tokens = chars + [c + "</w>" for c in chars] + ["<|startoftext|>", "<|endoftext|>"]
    return {tok: i for i, tok in enumerate(tokens)}


def make_tiny_model(
    out_dir: str | Path,
    *,
    resolution: int = TINY_RESOLUTION,
    prediction_type: PredictionType = "epsilon",
    beta_schedule: Literal["scaled_linear", "linear"] = "scaled_linear",
    seed: int = 0,
    size: ModelSize = "tiny",
    variant: Literal["fp16"] | None = None,
) -> Path:
    """Write a tiny random-weight SD pipeline to `out_dir`; the same seed gives the same weights.

    `variant="fp16"` writes only half-precision `*.fp16.safetensors` weights, as the common
    SD downloads hold.
    """
    import torch
    from diffusers import (
        AutoencoderKL,
        DDPMScheduler,
        StableDiffusionPipeline,
        UNet2DConditionModel,
    )
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

    if resolution % 8 or resolution < 16:
        raise ValueError(f"resolution must be a multiple of 8 and at least 16, got {resolution}")
    if size not in ("tiny", "real-width"):
        raise ValueError(f"size must be tiny or real-width, got {size!r}")
    if variant not in (None, "fp16"):
        raise ValueError(f"variant must be fp16 or None, got {variant!r}")
    real = size == "real-width"
    out = Path(out_dir)
    torch.manual_seed(seed)
    vocab = _byte_level_vocab()
    tokenizer = CLIPTokenizer(vocab=vocab, merges=[], model_max_length=77)
    text_encoder = CLIPTextModel(
        CLIPTextConfig(
            vocab_size=len(vocab),
            hidden_size=1024 if real else 32,  # SD 2.1's OpenCLIP-H width
            intermediate_size=4096 if real else 64,
            num_hidden_layers=1 if real else 2,
            num_attention_heads=16 if real else 4,
            max_position_embeddings=77,
            bos_token_id=vocab["<|startoftext|>"],
            eos_token_id=vocab["<|endoftext|>"],
            pad_token_id=vocab["<|endoftext|>"],
        )
    )
    vae = AutoencoderKL(
        in_channels=3,
        out_channels=3,
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
        block_out_channels=(64, 128, 256, 256) if real else (8, 16, 16, 16),
        layers_per_block=1,
        latent_channels=4,
        norm_num_groups=32 if real else 4,
        sample_size=resolution,
    )
    if real:  # SD 2.1's first two levels: 64-wide heads, linear projections, cross dim 1024
        unet = UNet2DConditionModel(
            sample_size=resolution // 8,
            in_channels=4,
            out_channels=4,
            down_block_types=("CrossAttnDownBlock2D", "CrossAttnDownBlock2D"),
            up_block_types=("CrossAttnUpBlock2D", "CrossAttnUpBlock2D"),
            block_out_channels=(320, 640),
            layers_per_block=1,
            cross_attention_dim=1024,
            attention_head_dim=(5, 10),  # diffusers' legacy name: heads per level, 64 wide
            use_linear_projection=True,
            norm_num_groups=32,
        )
    else:
        unet = UNet2DConditionModel(
            sample_size=resolution // 8,
            in_channels=4,
            out_channels=4,
            down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
            up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"),
            block_out_channels=(32, 64),
            layers_per_block=1,
            cross_attention_dim=32,
            attention_head_dim=8,
            norm_num_groups=8,
        )
    scheduler = DDPMScheduler(
        num_train_timesteps=1000,
        beta_start=0.00085,
        beta_end=0.012,
        beta_schedule=beta_schedule,
        prediction_type=prediction_type,
        clip_sample=False,
        steps_offset=1,
    )
    pipe = StableDiffusionPipeline(
        vae=vae,
        text_encoder=text_encoder,
        tokenizer=tokenizer,
        unet=unet,
        scheduler=scheduler,
        safety_checker=None,
        feature_extractor=None,
        requires_safety_checker=False,
    )
    if variant == "fp16":
        pipe.to(torch.float16)  # type: ignore[attr-defined]
    pipe.save_pretrained(out, safe_serialization=True, variant=variant)  # type: ignore[attr-defined]
    return out
