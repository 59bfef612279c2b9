"""Validation of scoring requests, shared by every protocol (gRPC, HTTP) and both services.

A protocol shell decodes its body into plain values and calls `parse_score_request` (images),
which returns a `ScoreJob` or raises `InvalidRequest` with a one-line reason. The reward
parameters every call shares (noise range, weights, noise samples, variant, negative prompt)
are validated by `parse_reward_params`, for images here and for video sessions and clips by
`tadpole.server.video_service`; `reward_values` reads them off any wire message. Nothing is
silently corrected.
"""

from __future__ import annotations

import math
import secrets
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from tadpole.common.status import InvalidRequest as InvalidRequest
from tadpole.common.wire import WireError, decode_frames
from tadpole.server.reward import (
    DEFAULT_NORMALIZATION,
    DEFAULT_VARIANT,
    TERM_NORMALIZATIONS,
    VARIANTS,
    W_ALIGN,
    W_REC,
    RewardVariant,
)
from tadpole.server.scorer import NOISE_RANGE_IMAGE, ScoreJob

MAX_WEIGHT = 1e6
"""Largest accepted w_align / w_rec."""


@dataclass(frozen=True)
class Limits:
    """What one request may ask for."""

    max_request_frames: int = 256
    """Frames per request."""
    max_frame_side: int = 2048
    """Pixels per frame side (H and W)."""
    max_prompt_chars: int = 512
    """Characters per prompt."""
    max_noise_samples: int = 16
    """Noise draws per frame."""


@dataclass(frozen=True)
class RewardParams:
    """The reward parameters (ScoreJob's): validated ones, or a server's defaults for those a
    request leaves unset (`Defaults`)."""

    noise_range: tuple[int, int] = NOISE_RANGE_IMAGE
    w_align: float = W_ALIGN
    w_rec: float = W_REC
    noise_samples: int = 1
    variant: RewardVariant = DEFAULT_VARIANT
    negative_prompt: str | None = None
    """As a default: for contrastive requests that send none."""
    normalization: str = DEFAULT_NORMALIZATION
    """The pointwise f of each weighted term (`tadpole.server.reward.normalize_term`)."""


Defaults = RewardParams
"""What a request gets for the parameters it leaves unset."""


def _check_weight(name: str, value: float | None, default: float) -> float:
    if value is None:
        return default
    if not math.isfinite(value) or not 0.0 <= value <= MAX_WEIGHT:
        raise InvalidRequest(f"{name} must be finite and in [0, {MAX_WEIGHT:g}], got {value}")
    return float(value)


def check_prompt(name: str, prompt: str, limits: Limits) -> str:
    """The prompt, or InvalidRequest if it is blank or too long."""
    if not prompt or not prompt.strip():
        raise InvalidRequest(f"{name} is empty")
    if len(prompt) > limits.max_prompt_chars:
        raise InvalidRequest(
            f"{name} has {len(prompt)} characters; the limit is {limits.max_prompt_chars}"
        )
    return prompt


def _check_variant(
    variant: str | None, negative_prompt: str | None, limits: Limits, defaults: Defaults
) -> tuple[RewardVariant, str | None]:
    """The request's variant (unset or empty: the server default) and its negative prompt."""
    chosen = variant or defaults.variant
    if chosen not in VARIANTS:
        raise InvalidRequest(f"variant must be one of {', '.join(VARIANTS)}; got {chosen!r}")
    if chosen == "contrastive":
        negative_prompt = negative_prompt or defaults.negative_prompt
        if not negative_prompt:
            raise InvalidRequest("the contrastive variant needs a negative_prompt")
        return chosen, check_prompt("negative_prompt", negative_prompt, limits)
    if negative_prompt:
        raise InvalidRequest(
            f"negative_prompt is only used by the contrastive variant, not {chosen!r}"
        )
    return chosen, None


def _check_normalization(normalization: str | None, defaults: Defaults) -> str:
    chosen = normalization or defaults.normalization
    if chosen in ("minmax", "standardize"):
        raise InvalidRequest(
            f"normalization {chosen!r} needs running statistics: ask the server for 'direct' "
            "and let the learner rescale (reward_norm)"
        )
    if chosen not in TERM_NORMALIZATIONS:
        raise InvalidRequest(
            f"normalization must be one of {', '.join(TERM_NORMALIZATIONS)}; got {chosen!r}"
        )
    return chosen


def parse_reward_params(
    *,
    noise_range: tuple[int, int] | None,
    w_align: float | None,
    w_rec: float | None,
    noise_samples: int,
    variant: str | None,
    negative_prompt: str | None,
    limits: Limits,
    defaults: Defaults,
    num_train_timesteps: int,
    normalization: str | None = None,
) -> RewardParams:
    """Plain reward-parameter values -> RewardParams, or InvalidRequest with the reason.

    Unset is None (0 for noise_samples, None or "" for variant and negative_prompt) and takes
    the default. Every protocol and both services (images, video windows) validate here.
    """
    chosen, negative = _check_variant(variant, negative_prompt, limits, defaults)
    if noise_range is None:
        noise_range = defaults.noise_range
    low, high = int(noise_range[0]), int(noise_range[1])
    if not 0 <= low < high <= num_train_timesteps:
        raise InvalidRequest(
            f"noise_range [{low}, {high}) must satisfy 0 <= low < high <= {num_train_timesteps}"
        )
    if noise_samples == 0:
        noise_samples = defaults.noise_samples
    if not 1 <= noise_samples <= limits.max_noise_samples:
        raise InvalidRequest(
            f"noise_samples must be in [1, {limits.max_noise_samples}], got {noise_samples}"
        )
    return RewardParams(
        noise_range=(low, high),
        w_align=_check_weight("w_align", w_align, defaults.w_align),
        w_rec=_check_weight("w_rec", w_rec, defaults.w_rec),
        noise_samples=int(noise_samples),
        variant=chosen,
        negative_prompt=negative,
        normalization=_check_normalization(normalization, defaults),
    )


def reward_values(message: Any) -> dict[str, Any]:
    """A wire message's reward parameters as plain values for `parse_reward_params`.

    ScoreRequest, VideoStart and ScoreClipRequest carry them in `params` (a RewardParams
    message, newer clients) or in their own older fields (older clients); each parameter is
    read from whichever sets it, and one set in both places is refused.
    """
    inner = _plain_reward_values(message.params) if message.HasField("params") else None
    return merge_reward_values(_plain_reward_values(message), inner)


def merge_reward_values(own: dict[str, Any], params: dict[str, Any] | None) -> dict[str, Any]:
    """A request's older reward fields merged with its `params` ones (either may be unset)."""
    if params is None:
        return own
    for name, value in params.items():
        if not _unset(name, value) and not _unset(name, own[name]):
            raise InvalidRequest(f"{name} is set both in params and in the older field")
    return {name: own[name] if _unset(name, params[name]) else params[name] for name in own}


def _unset(name: str, value: Any) -> bool:
    """Whether a plain reward value means "the default": None for the optional fields (an
    explicit 0.0 weight is a value), 0 only for noise_samples, which proto3 cannot leave unset."""
    return value is None or (name == "noise_samples" and value == 0)


def _plain_reward_values(m: Any) -> dict[str, Any]:
    fields = m.DESCRIPTOR.fields_by_name
    return {
        "noise_range": (m.noise_range.low, m.noise_range.high)
        if m.HasField("noise_range")
        else None,
        "w_align": m.w_align if m.HasField("w_align") else None,
        "w_rec": m.w_rec if m.HasField("w_rec") else None,
        "noise_samples": int(m.noise_samples) if "noise_samples" in fields else 0,
        "variant": (m.variant or None) if "variant" in fields else None,
        "negative_prompt": (m.negative_prompt or None) if "negative_prompt" in fields else None,
        "normalization": (m.normalization or None) if "normalization" in fields else None,
    }


def parse_score_request(
    *,
    prompt: str,
    frames: bytes,
    shape: Sequence[int],
    seeds: Sequence[int],
    noise_range: tuple[int, int] | None,
    w_align: float | None,
    w_rec: float | None,
    noise_samples: int,
    limits: Limits,
    defaults: Defaults,
    num_train_timesteps: int,
    variant: str | None = None,
    negative_prompt: str | None = None,
    timestep_seeds: Sequence[int] = (),
    normalization: str | None = None,
) -> ScoreJob:
    """Plain request values -> a validated ScoreJob, or InvalidRequest with the reason.

    `variant` None or "" means the server default; `negative_prompt` None or "" means none.
    `timestep_seeds` empty means each frame's noise levels come from its own seed.
    """
    check_prompt("prompt", prompt, limits)
    params = parse_reward_params(
        noise_range=noise_range,
        w_align=w_align,
        w_rec=w_rec,
        noise_samples=noise_samples,
        variant=variant,
        negative_prompt=negative_prompt,
        limits=limits,
        defaults=defaults,
        num_train_timesteps=num_train_timesteps,
        normalization=normalization,
    )
    try:
        batch = decode_frames(
            frames, shape, max_frames=limits.max_request_frames, max_side=limits.max_frame_side
        )
    except WireError as e:
        raise InvalidRequest(str(e)) from None
    n = batch.shape[0]
    if len(seeds) not in (0, n):
        raise InvalidRequest(f"{len(seeds)} seeds for {n} frames: send none or one per frame")
    seed_array = (
        np.asarray(seeds, dtype=np.uint64)
        if len(seeds)
        else np.frombuffer(secrets.token_bytes(8 * n), dtype=np.uint64).copy()
    )
    if len(timestep_seeds) not in (0, n):
        raise InvalidRequest(
            f"{len(timestep_seeds)} timestep_seeds for {n} frames: send none or one per frame"
        )
    return ScoreJob(
        frames=batch,
        prompt=prompt,
        seeds=seed_array,
        **vars(params),  # its fields (asdict would deep-copy them)
        timestep_seeds=np.asarray(timestep_seeds, dtype=np.uint64) if len(timestep_seeds) else None,
    )
