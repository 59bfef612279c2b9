"""Batch invariance at SD's real widths: a frame scores bitwise the same alone or in a batch.

The tiny model's widest layer has K = 256, where CPU kernels happen to be invariant; at SD's
widths (K = 1280, 5120, 1024-wide cross-attention, 3x3 convolutions over 320+ channels) they
are not, so these tests use those widths. Plain ops are compared with their batch-invariant
versions at those widths, and the `real-width` make-tiny-model size end to end.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tadpole.server.invariant import (
    LINEAR_ROWS,
    BatchInvariantAttnProcessor,
    BatchInvariantConv2d,
    BatchInvariantGroupNorm,
    BatchInvariantLinear,
    as_in_fixed_chunks,
    in_fixed_chunks,
    make_batch_invariant,
)
from tadpole.server.scorer import ScoreJob

DTYPES = [torch.float32, torch.bfloat16]


def _alone_and_in_batch(op, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """op(x[:1]) and op(x)[:1]: the first sample alone and inside the whole batch."""
    with torch.inference_mode():
        return op(x[:1]), op(x)[:1]


@pytest.mark.parametrize("dtype", DTYPES)
def test_fixed_shape_gemm_rows_depend_on_neither_position_nor_company(dtype):
    """What BatchInvariantLinear relies on: in a GEMM of one shape, a row's result is fixed."""
    g = torch.Generator().manual_seed(0)
    w = torch.randn(1280, 5120, generator=g).to(dtype)
    x = torch.randn(LINEAR_ROWS, 5120, generator=g).to(dtype)
    y = torch.nn.functional.linear(x, w)
    perm = torch.randperm(LINEAR_ROWS, generator=g)
    torch.testing.assert_close(torch.nn.functional.linear(x[perm], w), y[perm], atol=0, rtol=0)
    lonely = torch.zeros_like(x)
    lonely[-1] = x[0]
    torch.testing.assert_close(torch.nn.functional.linear(lonely, w)[-1], y[0], atol=0, rtol=0)


def _linear(k: int, n: int) -> torch.nn.Linear:
    return torch.nn.Linear(k, n)


def _ops() -> dict[str, tuple[torch.nn.Module, tuple[int, ...]]]:
    """Each wrapped op at one of SD's widths, with its input shape for a batch of 4."""
    torch.manual_seed(0)
    return {
        "linear 3-D 1280->1280 (attention projection)": (_linear(1280, 1280), (4, 64, 1280)),
        "linear 3-D 5120->1280 (feed-forward out)": (_linear(5120, 1280), (4, 16, 5120)),
        "linear 3-D 1024->640 (cross-attention k, v)": (_linear(1024, 640), (4, 77, 1024)),
        "linear 2-D 1280->1280 (timestep MLP)": (_linear(1280, 1280), (4, 1280)),
        "conv 3x3 320 channels": (torch.nn.Conv2d(320, 320, 3, padding=1), (4, 320, 8, 8)),
        "conv 3x3 1280 channels": (torch.nn.Conv2d(1280, 1280, 3, padding=1), (4, 1280, 4, 4)),
        "group norm 32 groups, 640 channels": (torch.nn.GroupNorm(32, 640), (4, 640, 8, 8)),
    }


@pytest.mark.parametrize("samples", [1, 2, 4], ids=lambda n: f"{n}-per-call")
@pytest.mark.parametrize("group_norm_as_is", [None, False], ids=["cpu-default", "wrapped"])
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("name", list(_ops()))
def test_each_op_at_sd_widths_is_batch_invariant_and_still_the_op(
    name, dtype, group_norm_as_is, samples
):
    """Wrapped (off the CPU) or, for GroupNorm on the CPU, as is: bitwise alone and in a batch
    (a batch of 4 is 1, 2 or 4 calls of `samples` samples; alone is 1 padded call)."""
    plain, shape = _ops()[name]
    plain = plain.to(dtype).eval()
    x = torch.randn(shape, generator=torch.Generator().manual_seed(1)).to(dtype)
    with torch.inference_mode():
        reference = plain(x)
    invariant = make_batch_invariant(
        plain, samples_per_call=samples, group_norm_as_is=group_norm_as_is
    )
    wrapped = BatchInvariantLinear | BatchInvariantConv2d | BatchInvariantGroupNorm
    row_wise = isinstance(plain, torch.nn.GroupNorm) and group_norm_as_is is None
    assert type(invariant) is torch.nn.GroupNorm if row_wise else isinstance(invariant, wrapped)
    alone, in_batch = _alone_and_in_batch(invariant, x)
    torch.testing.assert_close(alone, in_batch, atol=0, rtol=0)
    with torch.inference_mode():
        torch.testing.assert_close(invariant(x), reference)  # the same op, to rounding


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("width", [320, 640, 1280])
def test_attention_at_sd_widths_is_batch_invariant_and_still_attention(dtype, width):
    """Self- and cross-attention at SD's widths and token counts, in batches of 2 to 5."""
    from diffusers.models.attention_processor import Attention

    torch.manual_seed(0)
    tokens = {320: 256, 640: 64, 1280: 16}[width]  # 16x16, 8x8 and 4x4 latents
    heads = width // 64
    cross = Attention(width, cross_attention_dim=1024, heads=heads, dim_head=64)
    own = Attention(width, heads=heads, dim_head=64)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(5, tokens, width, generator=g).to(dtype)  # (B, L, C)
    text = torch.randn(5, 77, 1024, generator=g).to(dtype)
    for attn, context in ((cross.to(dtype).eval(), text), (own.to(dtype).eval(), None)):
        with torch.inference_mode():
            reference = attn(x, encoder_hidden_states=context)
        make_batch_invariant(attn)
        assert isinstance(attn.processor, BatchInvariantAttnProcessor)
        with torch.inference_mode():
            alone = attn(x[:1], encoder_hidden_states=None if context is None else context[:1])
            for n in (2, 3, 5):
                part = None if context is None else context[:n]
                together = attn(x[:n], encoder_hidden_states=part)
                torch.testing.assert_close(alone, together[:1], atol=0, rtol=0)
        torch.testing.assert_close(together, reference)


@pytest.mark.parametrize("samples", [2, 4])
def test_a_channels_last_conv_input_gives_a_frame_the_same_bits_alone_and_in_a_batch(samples):
    """A VAE's mid-block hands its convolution a channels-last tensor; a padded piece (the
    zeros are contiguous) must not switch that frame to another kernel than a full piece."""
    torch.manual_seed(0)
    conv = make_batch_invariant(
        torch.nn.Conv2d(256, 256, 3, padding=1).eval(), samples_per_call=samples
    )
    x = torch.randn(5, 256, 8, 8, generator=torch.Generator().manual_seed(1))
    x = x.to(memory_format=torch.channels_last)
    with torch.inference_mode():
        alone, in_batch = conv(x[:1]), conv(x)
        torch.testing.assert_close(alone, in_batch[:1], atol=0, rtol=0)
        torch.testing.assert_close(conv(x[samples:]), in_batch[samples:], atol=0, rtol=0)


def test_make_batch_invariant_twice_wraps_attention_once():
    from diffusers.models.attention_processor import Attention

    attn = Attention(64, heads=1, dim_head=64)
    make_batch_invariant(make_batch_invariant(attn))
    assert not isinstance(attn.processor.inner, BatchInvariantAttnProcessor)


class _Calls:
    """A row-wise op that records the row count of every call it gets."""

    def __init__(self, op):
        self.op, self.rows = op, []

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        self.rows.append(x.shape[0])
        return self.op(x)


class _Owner:
    """Stands in for the module that keeps the verdicts."""


def test_a_whole_call_is_taken_where_it_gave_the_pieces_bits_and_only_then():
    x = torch.randn(10, 3, generator=torch.Generator().manual_seed(0))
    row_wise = _Calls(lambda t: t * 2 + 1)
    owner = _Owner()
    first = as_in_fixed_chunks(owner, row_wise, 4, x)
    row_wise.rows.clear()
    again = as_in_fixed_chunks(owner, row_wise, 4, x)
    assert row_wise.rows == [10]  # checked once, then one whole call
    torch.testing.assert_close(again, in_fixed_chunks(row_wise, 4, x), atol=0, rtol=0)
    torch.testing.assert_close(first, again, atol=0, rtol=0)

    by_count = _Calls(lambda t: t + t.shape[0])  # each row's result depends on its company
    owner = _Owner()
    for _ in range(2):
        by_count.rows.clear()
        out = as_in_fixed_chunks(owner, by_count, 4, x)
        torch.testing.assert_close(out, x + 4, atol=0, rtol=0)  # the pieces' bits
    assert by_count.rows == [4, 4, 4]  # the whole call was refused for good


def test_a_small_input_is_padded_to_the_fewest_rows_that_give_the_pieces_bits():
    """A GEMM of 2 rows sums in another order than one of 4 or more: a lone frame's timestep
    MLP need not be padded to a whole 64-row piece, only to the 4 rows that match it."""
    below_four = _Calls(lambda t: t + (t.shape[0] < 4))
    owner = _Owner()
    x = torch.randn(2, 3)
    for _ in range(2):
        below_four.rows.clear()
        out = as_in_fixed_chunks(owner, below_four, 64, x)
        torch.testing.assert_close(out, x, atol=0, rtol=0)
    assert below_four.rows == [4]


def test_a_whole_call_that_changes_the_layout_is_refused():
    """Same values in other strides would let the next op pick another kernel."""

    def transposed_when_whole(t: torch.Tensor) -> torch.Tensor:
        return t.clone() if t.shape[0] == 4 else t.t().contiguous().t()

    layout = _Calls(transposed_when_whole)
    owner = _Owner()
    x = torch.randn(10, 3)
    as_in_fixed_chunks(owner, layout, 4, x)
    layout.rows.clear()
    out = as_in_fixed_chunks(owner, layout, 4, x)
    assert layout.rows == [4, 4, 4] and out.is_contiguous()


def test_every_signature_gets_its_own_verdict(monkeypatch):
    """The rows, the layout and the thread count each pick a kernel; cuDNN benchmarking picks
    by timing, so it gets none."""
    row_wise = _Calls(lambda t: t * 2)
    owner = _Owner()
    x = torch.randn(12, 8, 8)
    for args in (x[:10], x[:6], x[:6].transpose(1, 2)):
        row_wise.rows.clear()
        as_in_fixed_chunks(owner, row_wise, 4, args)
        assert len(row_wise.rows) > 1  # a new signature: checked first
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1 if threads > 1 else 2)
        row_wise.rows.clear()
        as_in_fixed_chunks(owner, row_wise, 4, x[:10])
        assert len(row_wise.rows) > 1
    finally:
        torch.set_num_threads(threads)
    monkeypatch.setattr(torch.backends.cudnn, "benchmark", True)
    row_wise.rows.clear()
    as_in_fixed_chunks(owner, row_wise, 4, x[:10])
    assert row_wise.rows == [4, 4, 4]


@pytest.mark.parametrize("kernel", [1, 3])
def test_a_convolution_whose_kernel_switches_with_the_batch_keeps_its_pieces(kernel):
    """At 1 thread PyTorch gives a 1x1 convolution of 16+ samples to oneDNN and fewer to its
    own kernel, which sums in another order: the check must see that, and a frame keep its bits
    alone and in a batch of 32 samples, whichever way each batch was run."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(0)
        conv = make_batch_invariant(
            torch.nn.Conv2d(64, 64, kernel, padding=kernel // 2).eval(), samples_per_call=4
        )
        x = torch.randn(32, 64, 16, 16, generator=torch.Generator().manual_seed(1))
        with torch.inference_mode():
            alone, in_batch = conv(x[:1]), conv(x)
            plain = torch.nn.Conv2d.forward(conv, x)
            torch.testing.assert_close(alone, in_batch[:1], atol=0, rtol=0)
            torch.testing.assert_close(conv(x[5:]), in_batch[5:], atol=0, rtol=0)
        verdicts = {key[1][0]: rows for key, rows in conv._chunk_size_verdicts.items()}
        if kernel == 1:
            assert verdicts[(32, 64, 16, 16)] == 4  # pieces
            assert not torch.equal(plain[:1], alone)  # the switch the check caught
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def real_width_model(tmp_path_factory) -> str:
    """The `real-width` make-tiny-model size: SD 2.1's widths, one layer per block."""
    from tadpole.server.tiny import make_tiny_model

    return str(make_tiny_model(tmp_path_factory.mktemp("models") / "rw", size="real-width"))


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_real_width_model_scores_bitwise_alone_and_in_any_batch(real_width_model, dtype):
    from tadpole.server.diffusion import DiffusionScorer

    scorer = DiffusionScorer(real_width_model, device="cpu", dtype=dtype)  # invariant: default
    frames = np.random.default_rng(0).integers(0, 256, (3, 64, 64, 3), dtype=np.uint8)
    seeds = np.array([11, 12, 13], dtype=np.uint64)
    alone = scorer.score([ScoreJob(frames[:1], "a person standing", seeds[:1])])[0]
    batch, other = scorer.score(
        [
            ScoreJob(frames, "a person standing", seeds),
            ScoreJob(frames[1:], "a dog running", seeds[1:]),
        ]
    )
    assert np.isfinite(batch.reward).all() and np.isfinite(other.reward).all()
    np.testing.assert_array_equal(batch.reward[:1], alone.reward)
    np.testing.assert_array_equal(batch.align[:1], alone.align)
    np.testing.assert_array_equal(batch.rec[:1], alone.rec)


# -- the benchmarks that print the mode's cost and the per-frame baseline ----------------------


def test_gpu_unet_bench_runs_batched_and_per_frame_both_modes_on_a_tiny_cpu_unet(tmp_path):
    """`bench gpu-unet --tiny --device cpu`: the GPU script's code path, small enough to test."""
    import json

    from tadpole.benchmarks.gpu_unet import main

    out = tmp_path / "gpu_unet.json"
    args = ["--tiny", "--device", "cpu", "--batches", "1", "2", "--iters", "1"]
    assert main([*args, "--dtypes", "float32", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["batch"], r["invariant"]) for r in rows] == [
        (1, "off"),
        (1, "on"),
        (2, "off"),
        (2, "on"),
    ]
    for r in rows:
        assert r["batched_frames_per_s"] > 0 and r["per_frame_frames_per_s"] > 0
        assert r["gain"] == pytest.approx(
            r["batched_frames_per_s"] / r["per_frame_frames_per_s"], rel=1e-9
        )


@pytest.mark.slow
def test_per_frame_bench_prints_the_loop_beside_the_batch_and_invariant_rewards_agree(capsys):
    from tadpole.benchmarks.per_frame import main

    assert main(["--models", "tiny", "--batches", "2", "--rounds", "1"]) == 0
    out = capsys.readouterr().out
    assert "per-frame loop" in out and "invariant / plain, batched" in out
    assert "batch and per-frame rewards bitwise equal: True" in out
    assert "load average" in out


@pytest.mark.slow
def test_gpu_invariance_script_runs_on_a_cpu_with_tiny_shapes(tmp_path):
    """The script the device tool runs, end to end on a CPU: invariance, then UNet throughput."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "scripts" / "gpu_invariance.py"
    done = subprocess.run(
        [sys.executable, str(script), "--device", "cpu", "--tiny", "--frames", "2"]
        + ["--batches", "1", "2"],
        env={**os.environ, "OUT": str(tmp_path)},
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "bitwise invariant in every dtype" in done.stdout
    invariance = json.loads((tmp_path / "gpu_invariance.json").read_text())
    assert {(r["dtype"], r["invariant"]) for r in invariance} == {
        (d, m) for d in ("float32", "bfloat16") for m in (False, True)
    }
    rows = json.loads((tmp_path / "gpu_unet.json").read_text())["rows"]
    assert [(r["batch"], r["invariant"]) for r in rows] == [
        (1, "off"),
        (1, "on"),
        (2, "off"),
        (2, "on"),
    ]


def test_the_wrapped_attention_hands_its_inner_processor_only_what_it_was_given():
    """The wrapper's own names must not leak into the call (a shadowed `args` once handed the
    inner processor the batch again as extra positional arguments)."""
    from diffusers.models.attention_processor import Attention, AttnProcessor2_0

    seen: list[tuple[int, dict]] = []

    class Recording(AttnProcessor2_0):
        def __call__(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None,
                     temb=None, *args, **kwargs):  # fmt: skip
            seen.append((len(args), dict(kwargs)))
            return super().__call__(attn, hidden_states, encoder_hidden_states, attention_mask,
                                    temb)  # fmt: skip

    attn = Attention(64, heads=1, dim_head=64)
    attn.set_processor(Recording())
    make_batch_invariant(attn)
    with torch.inference_mode():
        attn(torch.randn(3, 16, 64))
    assert seen and all(call == (0, {}) for call in seen), seen
