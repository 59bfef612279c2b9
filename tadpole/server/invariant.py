"""Batch-invariant execution: a frame's result must not depend on its batch company.

Kernels pick their blocking, and so their reduction order, by the shape they are given: a
GEMM with M = 256 rows sums a row's products in another order than one with M = 64 (measured
on this CPU at SD's widths: a 1280 -> 1280 projection fed (4, 64, 1280) gives sample 0 a
different result than fed (1, 64, 1280); so do 3x3 convolutions at 320..2560 channels, NCHW
and channels-last alike), and the reward's weights (w_align = 2000) magnify a few ulps of the
noise prediction past 1e-5 in fp32 and to ~1e-2 in bf16.

So every op whose kernel sees the batch runs on pieces of ONE fixed shape, whatever the batch:

- `Linear` (any rank: the timestep MLP's (B, K), the transformers' (B, L, K), the motion
  modules' (B h w, n, K)): its rows in GEMMs of exactly `LINEAR_ROWS` rows, the last padded
  with zero rows. A row's result in a fixed-shape GEMM does not depend on its position or on
  the other rows (checked by `tests/test_invariance.py`).
- `Conv2d`: pieces of exactly `samples_per_call` samples (the last padded with zero samples),
  contiguous: a piece of one shape and layout gets one kernel, and a sample's result in it
  depends on neither its position nor its company (its reductions never cross samples). The
  scorer gives the UNet `2 * FRAMES_PER_CALL` (a frame is a conditional and an unconditional
  sample) and the VAE `FRAMES_PER_CALL`, so a pair of frames runs unpadded and a lone frame
  pays for one padded frame.
- `GroupNorm`: one sample at a time off the CPU. On a CPU, as is: its kernel computes each
  (sample, group) alone, the same in any batch (checked at SD's widths, fp32 and bf16), and
  running it a sample at a time cost about a fifth of the toy model's time at batch 2.
- attention (SDPA and its projections): spatial attention in pieces of `samples_per_call`
  entries, as the convolutions; the motion modules' temporal attention (entries are pixels, n
  frames each) in pieces of `ATTENTION_TOKENS` query tokens' worth of entries; each padded
  with zero entries. (Plain SDPA passes the op-level
  check on this CPU but not the real-width model end to end, so it stays chunked.)
- `LayerNorm`, elementwise ops, softmax: row-wise kernels, no reduction across rows; as is.

The pieces define each result; they need not be how it is computed. Many kernels give every
entry the same bits at any batch size (on this CPU most convolutions do at every N >= 2, and
the attention), so each wrapped op checks, once per argument signature (shapes, strides,
dtype, device, threads), whether one whole-batch call gives the pieces' bits and layout on
random arguments of that signature, and from then on makes one call where it does and the
pieces where it does not (`as_in_fixed_chunks`). A kernel is picked by the shapes, not the
values, so the verdict holds for every batch of that signature. It catches what a fixed rule
cannot foresee: a 1x1 convolution goes to oneDNN at 16 samples and to PyTorch's own kernel
below, on one thread; GEMMs reblock by their row count. The first batch of each size pays for
the check (about twice its ops' time).

The same holds on a GPU (fixed shapes give cuBLAS/cuDNN/SDPA one kernel each);
`scripts/gpu_invariance.py` checks it there.

Cost (`tadpole bench real-arch --repeats 5`, real-width model, 2-core CPU at load 0.8-1.2, 3
runs): 0.7-1.1x s/frame in float32 and 0.9-1.1x in bfloat16 against the mode off, the machine's
noise being larger than the mode's cost; the first batch of each size pays for its checks. On
the shipped toy model (`tadpole bench per-frame`, 1 thread, 5 rounds, 3 runs) invariant / plain
throughput is 0.94-0.98 at batch 2 and 0.96-1.14 at batch 16: at batch 16 only the 22 1x1
convolutions keep their pieces (at 32 samples they would switch kernels), and a lone frame's
two-row timestep GEMMs are padded to 4 rows.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F

FRAMES_PER_CALL = 2
"""Frames' worth of samples per Conv2d or spatial attention call: a pair runs unpadded."""

LINEAR_ROWS = 64
"""Rows per GEMM call of a batch-invariant Linear: every call has exactly this many."""

ATTENTION_TOKENS = 256
"""Query tokens per attention call: ceil(ATTENTION_TOKENS / tokens per entry) entries."""


def _pad_rows(x: torch.Tensor, rows: int) -> torch.Tensor:
    """x with zero rows appended along dim 0 up to `rows`."""
    short = rows - x.shape[0]
    return x if short == 0 else torch.cat([x, x.new_zeros(short, *x.shape[1:])])


def in_fixed_chunks(
    fn: Callable[..., torch.Tensor], size: int, x: torch.Tensor, *more: torch.Tensor | None
) -> torch.Tensor:
    """fn over dim-0 chunks of exactly `size` entries (the last zero-padded), concatenated.

    `more` are further arguments chunked the same way (None passes through as None); every
    call of `fn` therefore sees the same shapes, however long dim 0 is.
    """
    n = x.shape[0]
    if n == size:
        return fn(x, *more)
    outs = []
    for start in range(0, n, size):
        stop = min(start + size, n)
        parts: list[torch.Tensor | None] = [_pad_rows(x[start:stop], size)]
        parts += [None if m is None else _pad_rows(m[start:stop], size) for m in more]
        outs.append(fn(*parts)[: stop - start])
    return torch.cat(outs)


def _signature(args: tuple[torch.Tensor | None, ...]) -> tuple[Any, ...]:
    """What picks a kernel: each argument's shape, strides, dtype and device, and the threads."""
    return (
        torch.get_num_threads(),
        *(None if t is None else (t.shape, t.stride(), t.dtype, t.device) for t in args),
    )


def _probe(t: torch.Tensor | None, g: torch.Generator) -> torch.Tensor | None:
    """A random stand-in for a floating-point argument, in its layout (zeros would hide any
    reduction order, and a layout can pick the kernel)."""
    if t is None or not t.is_floating_point():
        return t
    noise = torch.randn(t.shape, generator=g, dtype=torch.float32)
    return torch.empty_like(t).copy_(noise)  # t's strides where they are dense, else contiguous


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """The same bits in the same layout (the next op's kernel can depend on the layout)."""
    return a.stride() == b.stride() and torch.equal(a, b)


def _chunk_sizes(n: int, size: int) -> list[int]:
    """What may stand in for chunks of `size` at n entries: one whole call, or for fewer
    entries than `size`, one call padded to a power of two between them."""
    smaller = [2**k for k in range(1, size.bit_length()) if n < 2**k < size]
    return [n, *smaller]


def as_in_fixed_chunks(
    owner: object,
    fn: Callable[..., torch.Tensor],
    size: int,
    x: torch.Tensor,
    *more: torch.Tensor | None,
) -> torch.Tensor:
    """`in_fixed_chunks(fn, size, x, *more)`'s bits, from one call where one call gives them.

    A kernel's blocking is picked by the shapes it is given, not by the values, so whether one
    call over the whole dim 0 gives every entry the bits its fixed-size chunks give it is a
    property of the shapes. `owner` (the module) keeps that verdict per argument signature: the
    first call with a signature compares, on random arguments of those shapes, the chunks with
    one whole call, and for fewer entries than `size` with one call padded to each power of two
    below `size`; every later call takes the first that gave the chunks' bits and layout, or
    the chunks. (On this CPU most convolutions match at every N >= 2; a 1x1 convolution
    switches kernels at 16 samples, and a GEMM of 2 rows sums in another order than one of 4 or
    more.) Off when cuDNN benchmarks its algorithms, whose choice then depends on timing.
    """
    if x.shape[0] == size or torch.backends.cudnn.benchmark:
        return in_fixed_chunks(fn, size, x, *more)
    verdicts: dict[tuple[Any, ...], int] = owner.__dict__.setdefault("_chunk_size_verdicts", {})
    args = (x, *more)
    key = _signature(args)
    rows = verdicts.get(key)
    if rows is None:
        g = torch.Generator().manual_seed(0)
        first, *rest = (_probe(t, g) for t in args)
        assert first is not None
        rows = size
        if _signature((first, *rest)) == key:  # the probe kept every argument's strides
            reference = in_fixed_chunks(fn, size, first, *rest)
            for candidate in _chunk_sizes(x.shape[0], size):
                if _same(in_fixed_chunks(fn, candidate, first, *rest), reference):
                    rows = candidate
                    break
        verdicts[key] = rows
    return in_fixed_chunks(fn, rows, x, *more)


class BatchInvariantLinear(torch.nn.Linear):
    """Linear computed in GEMMs of exactly LINEAR_ROWS rows, whatever the input's rank."""

    def forward(self, input: torch.Tensor) -> torch.Tensor:  # nn.Linear's name: callers pass input=
        rows = input.reshape(-1, input.shape[-1])  # (M, K)
        linear = lambda r: F.linear(r, self.weight, self.bias)  # noqa: E731
        y = as_in_fixed_chunks(self, linear, LINEAR_ROWS, rows)
        return y.reshape(*input.shape[:-1], y.shape[-1])  # (..., N)


class BatchInvariantConv2d(torch.nn.Conv2d):
    """Conv2d run on exactly `samples_per_call` samples a call (the last call zero-padded)."""

    samples_per_call = 1

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        if input.dim() != 4:  # unbatched (C, H, W): nothing to be invariant to
            return super().forward(input)
        # One memory layout too: a channels-last piece would get another kernel than a
        # contiguous one, and zero padding (contiguous) would change which a frame gets.
        conv = super().forward
        return as_in_fixed_chunks(
            self, lambda x: conv(x.contiguous()), self.samples_per_call, input
        )


class BatchInvariantGroupNorm(torch.nn.GroupNorm):
    """GroupNorm run one sample at a time, so the kernel always sees N = 1."""

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        return as_in_fixed_chunks(self, super().forward, 1, input)


class BatchInvariantAttnProcessor:
    """Wraps a diffusers attention processor: fixed-size chunks of batch entries per call.

    An attention's work never crosses batch entries, so a chunk of entries gives each entry
    what the whole batch gives it; each call sees ceil(ATTENTION_TOKENS / tokens per entry)
    entries (the last chunk padded with zeros), whatever the batch size.
    """

    def __init__(self, inner: Any, entries_per_call: int | None = None):
        self.inner = inner
        self.entries_per_call = entries_per_call

    def __call__(
        self,
        attn: Any,
        hidden_states: torch.Tensor,
        encoder_hidden_states: torch.Tensor | None = None,
        attention_mask: torch.Tensor | None = None,
        temb: torch.Tensor | None = None,
        *args: Any,
        **kwargs: Any,
    ) -> torch.Tensor:
        """The inner processor's output for every entry, computed chunk by chunk."""
        n = hidden_states.shape[0]
        channels = hidden_states.shape[-1 if hidden_states.dim() == 3 else 1]  # (B, L, C) or 4-D
        tokens = hidden_states[0].numel() // channels  # query tokens per entry
        per_call = self.entries_per_call or max(1, -(-ATTENTION_TOKENS // max(1, tokens)))
        batched_mask = attention_mask is not None and attention_mask.shape[0] == n

        def call(
            h: torch.Tensor,
            e: torch.Tensor | None,
            m: torch.Tensor | None,
            t: torch.Tensor | None,
        ) -> torch.Tensor:
            return self.inner(
                attn,
                h,
                e,
                m if batched_mask else attention_mask,
                t,
                *args,
                **kwargs,
            )

        mask = attention_mask if batched_mask else None
        batched = (hidden_states, encoder_hidden_states, mask, temb)  # `args` is call's
        return as_in_fixed_chunks(self, call, per_call, *batched)


def make_batch_invariant(
    model: torch.nn.Module, *, samples_per_call: int = 1, group_norm_as_is: bool | None = None
):
    """Switch a diffusers model, in place, to batch-invariant execution (see the module doc).

    `group_norm_as_is` leaves GroupNorm as it is: the CPU kernel computes each (sample, group)
    alone, the same in any batch (`tests/test_invariance.py` checks it at SD's widths and the
    real-width model end to end), so running it a sample at a time only costs time there.
    None: as is on a CPU model, one sample at a time elsewhere.
    """
    from diffusers.models.attention_processor import Attention

    if group_norm_as_is is None:
        first = next(model.parameters(), None)
        group_norm_as_is = first is None or first.device.type == "cpu"
    for name, m in model.named_modules():
        if type(m) is torch.nn.GroupNorm and not group_norm_as_is:
            m.__class__ = BatchInvariantGroupNorm
        elif type(m) is torch.nn.Linear:
            m.__class__ = BatchInvariantLinear
        elif type(m) is torch.nn.Conv2d:
            m.__class__ = BatchInvariantConv2d
            m.samples_per_call = samples_per_call  # type: ignore[assignment]
        elif isinstance(m, Attention) and not isinstance(m.processor, BatchInvariantAttnProcessor):
            temporal = "motion_modules" in name  # entries are pixels, n frames each
            entries = None if temporal else samples_per_call
            m.set_processor(BatchInvariantAttnProcessor(m.processor, entries))  # type: ignore[arg-type]
    return model
