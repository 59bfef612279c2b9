"""Batch-invariant CPU execution: a frame's result must not depend on its batch company.

CPU kernels pick their reduction order by batch size: oneDNN convolutions in NCHW, the
channels-last group-norm kernel, and small-M GEMMs (the UNet's timestep MLP) all give
per-sample results that drift by a few ulps between batch 1 and batch 32, and the reward's
weights (w_align = 2000) magnify that past 1e-5. In channels-last layout the convolutions
are invariant; group norm then runs on an NCHW copy, and 2-D linears as a fixed-order
elementwise reduction. Measured on the tiny model: bitwise-equal rewards for N = 1..32, at
no cost in speed. On GPUs this is off: half precision sets the tolerance there.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

_ROWS_PER_CHUNK = 16


class BatchInvariantGroupNorm(torch.nn.GroupNorm):
    """GroupNorm computed on an NCHW-contiguous copy, returned in the input's layout."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        channels_last = (
            x.dim() == 4
            and not x.is_contiguous()
            and x.is_contiguous(memory_format=torch.channels_last)
        )
        y = F.group_norm(x.contiguous(), self.num_groups, self.weight, self.bias, self.eps)
        return y.contiguous(memory_format=torch.channels_last) if channels_last else y


class BatchInvariantLinear(torch.nn.Linear):
    """Linear whose 2-D inputs are reduced row by row in a fixed order (no M-dependent GEMM)."""

    def forward(self, input: torch.Tensor) -> torch.Tensor:  # nn.Linear's name: callers pass input=
        x = input
        if x.dim() != 2:
            return F.linear(x, self.weight, self.bias)
        rows = [
            (chunk[:, None, :] * self.weight[None]).sum(-1)  # (m, out)
            for chunk in x.split(_ROWS_PER_CHUNK)
        ]
        y = torch.cat(rows)
        return y if self.bias is None else y + self.bias


def make_batch_invariant(model: torch.nn.Module) -> torch.nn.Module:
    """Switch a diffusers model, in place, to batch-invariant CPU execution."""
    model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    for m in model.modules():
        if type(m) is torch.nn.GroupNorm:
            m.__class__ = BatchInvariantGroupNorm
        elif type(m) is torch.nn.Linear:
            m.__class__ = BatchInvariantLinear
    return model
