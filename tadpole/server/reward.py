"""The TADPoLe reward math (paper Section 3), as plain functions over tensors.

No model, no config, no device choice: the diffusion scorer, the mock scorer, the video
aggregator and the tests all call these and nothing re-derives them.

    align  = mean((eps_cond - eps_uncond)^2)
    rec    = mean((eps_uncond - eps)^2) - mean((eps_cond - eps)^2)
    reward = symlog(w_align * align) + symlog(w_rec * rec),  symlog(x) = sign(x) log(1 + |x|)

Means are per sample, over every non-batch dimension (C, H, W of the latent).

Reward variants (`variant_reward`); the paper's formula is the default:

    paper        symlog(w_align * align) + symlog(w_rec * rec)
    rec          symlog(w_rec * rec)
    contrastive  symlog(w_rec * (rec - rec_negative))

Normalisations (the paper's appendix, "Normalization Study"): `normalization` picks the f in
f(w_align * align) + f(w_rec * rec) (and f(w_rec * rec), f(w_rec * (rec - rec_negative))):

    symlog   f(x) = sign(x) log(1 + |x|)     (the default, the paper's choice)
    direct   f(x) = x                         ("direct scaling": no normalisation)
    symexp   f(x) = sign(x) (exp(|x|) - 1)

The two empirical ones rescale the direct-scaled reward x with running statistics (they need a
state, so the learner applies them per run and saves them with its checkpoints:
`tadpole.common.normalization.RewardStats`, numpy only, so the learner needs no server code):

    minmax        2 (x - min) / (max - min) - 1     (into [-1, 1] over what was seen)
    standardize   (x - mean) / std

`rec_negative` is `rec` with the negative prompt in place of the prompt (same x_t, same noise),
so `rec - rec_negative = mean((eps_neg - eps)^2) - mean((eps_cond - eps)^2)`: positive when the
prompt explains the noisy frame better than the negative prompt does. All three grow with
alignment. The paper's align term does not: it measures how much the text moves the
prediction, which is also large when the frame contradicts the prompt (a model trained on
cartpole frames scores "a pole pointing up" higher on hanging poles through it).
"""

from __future__ import annotations

from typing import Literal, get_args

import torch

# The defaults and variant names live in tadpole.common (no torch there); re-exported here.
from tadpole.common.defaults import DEFAULT_NORMALIZATION as DEFAULT_NORMALIZATION
from tadpole.common.defaults import DEFAULT_VARIANT as DEFAULT_VARIANT
from tadpole.common.defaults import VARIANTS as VARIANTS
from tadpole.common.defaults import W_ALIGN as W_ALIGN
from tadpole.common.defaults import W_REC as W_REC
from tadpole.common.defaults import RewardVariant as RewardVariant
from tadpole.common.defaults import RunNormalization, TermNormalization

PredictionType = Literal["epsilon", "v_prediction", "sample"]
TERM_NORMALIZATIONS: tuple[str, ...] = get_args(TermNormalization)
"""The pointwise ones, applied to each weighted term by the reward server."""
NORMALIZATIONS: tuple[str, ...] = TERM_NORMALIZATIONS + tuple(
    n for n in get_args(RunNormalization) if n != "none"
)
"""Every normalisation; the first three are pointwise (`TERM_NORMALIZATIONS`)."""


def _acc_dtype(*xs: torch.Tensor) -> torch.dtype:
    """At least float32: half-precision squares would lose the small differences."""
    dtype = torch.float32
    for x in xs:
        dtype = torch.promote_types(dtype, x.dtype)
    return dtype


def symlog(x: torch.Tensor) -> torch.Tensor:
    """sign(x) * log(1 + |x|)."""
    return torch.sign(x) * torch.log1p(torch.abs(x))


def symexp(x: torch.Tensor) -> torch.Tensor:
    """sign(x) * (exp(|x|) - 1), the inverse of symlog."""
    return torch.sign(x) * torch.expm1(torch.abs(x))


def normalize_term(x: torch.Tensor, normalization: str = DEFAULT_NORMALIZATION) -> torch.Tensor:
    """f(x) for a pointwise normalisation: symlog, direct (x itself) or symexp."""
    if normalization == "symlog":
        return symlog(x)
    if normalization == "direct":
        return x
    if normalization == "symexp":
        return symexp(x)
    raise ValueError(
        f"normalization {normalization!r} is not pointwise; expected one of "
        f"{', '.join(TERM_NORMALIZATIONS)} (minmax and standardize need running statistics)"
    )


def _per_sample_mean(x: torch.Tensor) -> torch.Tensor:
    """Mean over every dimension but the first: (B, ...) -> (B,)."""
    return x.reshape(x.shape[0], -1).mean(dim=1)


def align_rec(
    noise: torch.Tensor, eps_uncond: torch.Tensor, eps_cond: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample (align, rec) from the source noise and both noise predictions, each (B, ...)."""
    if not (noise.shape == eps_uncond.shape == eps_cond.shape):
        raise ValueError(
            f"shapes differ: noise {tuple(noise.shape)}, eps_uncond {tuple(eps_uncond.shape)}, "
            f"eps_cond {tuple(eps_cond.shape)}"
        )
    if noise.dim() < 1:
        raise ValueError("inputs need a batch dimension")
    dtype = _acc_dtype(noise, eps_uncond, eps_cond)
    noise, eps_uncond, eps_cond = noise.to(dtype), eps_uncond.to(dtype), eps_cond.to(dtype)
    align = _per_sample_mean((eps_cond - eps_uncond) ** 2)
    rec = _per_sample_mean((eps_uncond - noise) ** 2) - _per_sample_mean((eps_cond - noise) ** 2)
    return align, rec


def combine(
    align: torch.Tensor,
    rec: torch.Tensor,
    w_align: float = W_ALIGN,
    w_rec: float = W_REC,
    normalization: str = DEFAULT_NORMALIZATION,
) -> torch.Tensor:
    """reward = f(w_align * align) + f(w_rec * rec), elementwise; f symlog by default."""
    return normalize_term(w_align * align, normalization) + normalize_term(
        w_rec * rec, normalization
    )


def variant_reward(
    variant: RewardVariant,
    align: torch.Tensor,
    rec: torch.Tensor,
    rec_negative: torch.Tensor | None = None,
    *,
    w_align: float = W_ALIGN,
    w_rec: float = W_REC,
    normalization: str = DEFAULT_NORMALIZATION,
) -> torch.Tensor:
    """The reward of one variant from per-sample terms (see the module docstring), elementwise.

    `rec_negative` is needed by "contrastive" only; `w_align` is used by "paper" only;
    `normalization` is the pointwise f (symlog, direct or symexp).
    """
    if variant == "paper":
        return combine(align, rec, w_align, w_rec, normalization)
    if variant == "rec":
        return normalize_term(w_rec * rec, normalization)
    if variant == "contrastive":
        if rec_negative is None:
            raise ValueError("the contrastive variant needs rec_negative (a negative prompt)")
        return normalize_term(w_rec * (rec - rec_negative), normalization)
    raise ValueError(f"unknown reward variant {variant!r}; expected one of {', '.join(VARIANTS)}")


def _broadcast_like(a: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """(B,) -> (B, 1, ..., 1) to broadcast against x of shape (B, ...)."""
    return a.reshape(a.shape[0], *([1] * (x.dim() - 1))).to(x.dtype)


def to_epsilon(
    prediction: torch.Tensor,
    x_t: torch.Tensor,
    alpha_bar_t: torch.Tensor,
    prediction_type: PredictionType,
) -> torch.Tensor:
    """Turn a model output into a noise prediction, given x_t = sqrt(a) x0 + sqrt(1 - a) eps.

    `alpha_bar_t` is the cumulative alpha product at each sample's timestep, shape (B,).
    """
    if prediction_type == "epsilon":
        return prediction
    a = _broadcast_like(alpha_bar_t, x_t)
    if prediction_type == "v_prediction":  # v = sqrt(a) eps - sqrt(1 - a) x0
        return a.sqrt() * prediction + (1 - a).sqrt() * x_t
    if prediction_type == "sample":  # prediction is x0
        return (x_t - a.sqrt() * prediction) / (1 - a).sqrt()
    raise ValueError(f"unknown prediction_type {prediction_type!r}")
