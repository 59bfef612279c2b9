"""GPU: SD2.1-base-shaped (random-weight) UNet scoring passes: one CFG pass over
[uncond; cond], i.e. 2B UNet rows per batch of B frames. Per dtype, batch size and
batch-invariant mode (off, on): frames/s of one batched pass and of a per-frame loop (B passes
of one frame, as the authors' code scores), and the batching gain over that loop.

    tadpole bench gpu-unet [--batches 1 8 32] [--iters 20] [--dtypes float16 bfloat16]
        [--device cuda] [--tiny] [--out FILE.json]

`--tiny --device cpu` runs the same code on a small UNet of the same layout (for tests).
"""

from __future__ import annotations

import argparse
import copy
import json
import time


def sd21_base_unet(tiny: bool = False):
    """A UNet2DConditionModel with stable-diffusion-2-1-base's shape (weights random); `tiny`:
    the same layout at small widths and 8x8 latents."""
    from diffusers import UNet2DConditionModel

    if tiny:
        return UNet2DConditionModel(
            sample_size=8,
            in_channels=4,
            out_channels=4,
            block_out_channels=(32, 32, 64, 64),
            down_block_types=("CrossAttnDownBlock2D",) * 3 + ("DownBlock2D",),
            up_block_types=("UpBlock2D",) + ("CrossAttnUpBlock2D",) * 3,
            layers_per_block=1,
            norm_num_groups=8,
            cross_attention_dim=32,
            attention_head_dim=(2, 2, 4, 4),
            use_linear_projection=True,
        )
    return UNet2DConditionModel(
        sample_size=64,
        in_channels=4,
        out_channels=4,
        block_out_channels=(320, 640, 1280, 1280),
        down_block_types=("CrossAttnDownBlock2D",) * 3 + ("DownBlock2D",),
        up_block_types=("UpBlock2D",) + ("CrossAttnUpBlock2D",) * 3,
        layers_per_block=2,
        cross_attention_dim=1024,
        attention_head_dim=(5, 10, 20, 20),
        use_linear_projection=True,
    )


def _batched(unet, x, t, ctx) -> None:
    unet(x, t, encoder_hidden_states=ctx)


def _per_frame(unet, x, t, ctx) -> None:
    """One pass per frame: its uncond and cond rows (i and b + i) together, as the authors'."""
    import torch

    b = x.shape[0] // 2
    for i in range(b):
        rows = torch.tensor([i, b + i], device=x.device)
        unet(x[rows], t[rows], encoder_hidden_states=ctx[rows])


def _timed(fn, unet, args, calls: int, sync) -> float:
    """Seconds per call of fn(unet, *args), after one warm call."""
    import torch

    with torch.inference_mode():
        fn(unet, *args)
        sync()
        started = time.perf_counter()
        for _ in range(calls):
            fn(unet, *args)
        sync()
    return (time.perf_counter() - started) / calls


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tadpole bench gpu-unet",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--batches",
        type=int,
        nargs="+",
        default=[1, 8, 32],
        help="batch sizes to time (default: %(default)s)",
    )
    p.add_argument(
        "--iters",
        type=int,
        default=20,
        help="timed batched passes per case; the loop runs iters // B + 1 rounds",
    )
    p.add_argument("--dtypes", nargs="+", default=["float16", "bfloat16"])
    p.add_argument("--device", default="cuda", help="cuda (default), cuda:1, or cpu")
    p.add_argument("--tiny", action="store_true", help="a small UNet of the same layout")
    p.add_argument("--out", help="also write the figures as JSON here")
    a = p.parse_args(argv)
    import torch

    from tadpole.server.invariant import FRAMES_PER_CALL, make_batch_invariant

    if a.device.startswith("cuda") and not torch.cuda.is_available():
        print("gpu-unet: no CUDA device here; run it on a GPU machine (or --tiny --device cpu)")
        return 0
    device = torch.device(a.device)
    cuda = device.type == "cuda"

    def sync() -> None:
        if cuda:
            torch.cuda.synchronize(device)

    base = sd21_base_unet(a.tiny).eval().requires_grad_(False)
    side, ctx_dim = base.config.sample_size, base.config.cross_attention_dim
    name = torch.cuda.get_device_name(device) if cuda else "cpu"
    print(f"gpu-unet: {'tiny ' if a.tiny else ''}SD 2.1-base-shaped UNet on {name}")
    rows = []
    for dtype_name in a.dtypes:
        dtype = getattr(torch, dtype_name)
        plain = copy.deepcopy(base).to(device, dtype)
        on = copy.deepcopy(base).to(device, dtype)  # as the scorer runs it: cond + uncond
        unets = {"off": plain, "on": make_batch_invariant(on, samples_per_call=2 * FRAMES_PER_CALL)}
        for b in a.batches:
            x = torch.randn(2 * b, 4, side, side, device=device, dtype=dtype)
            t = torch.full((2 * b,), 450, device=device)
            ctx = torch.randn(2 * b, 77, ctx_dim, device=device, dtype=dtype)

            for mode, unet in unets.items():
                s_batched = _timed(_batched, unet, (x, t, ctx), max(1, a.iters), sync)
                s_loop = _timed(_per_frame, unet, (x, t, ctx), max(1, a.iters // b + 1), sync)
                rows.append(
                    {
                        "dtype": dtype_name,
                        "batch": b,
                        "invariant": mode,
                        "batched_frames_per_s": b / s_batched,
                        "per_frame_frames_per_s": b / s_loop,
                        "gain": s_loop / s_batched,
                    }
                )
                r = rows[-1]
                print(
                    f"  {dtype_name:8s} batch {b:3d} invariant {mode:3s}: batched "
                    f"{r['batched_frames_per_s']:8.1f} frames/s, per-frame loop "
                    f"{r['per_frame_frames_per_s']:8.1f} frames/s, gain {r['gain']:5.2f}x"
                )
        del plain, unets
        if cuda:
            torch.cuda.empty_cache()
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"device": name, "tiny": a.tiny, "rows": rows}, f, indent=2)
    return 0
