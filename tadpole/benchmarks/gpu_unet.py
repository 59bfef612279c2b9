"""GPU: SD2.1-base-shaped (random-weight) UNet scoring passes at batch 1, 8 and 32 in float16
and bfloat16: one CFG pass over [uncond; cond], i.e. 2B UNet rows. Needs CUDA.

    tadpole bench gpu-unet [--batches 1 8 32] [--iters 20] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import time


def sd21_base_unet():
    """A UNet2DConditionModel with stable-diffusion-2-1-base's shape (weights random)."""
    from diffusers import UNet2DConditionModel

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
        help="timed UNet calls per batch size (default: %(default)s)",
    )
    p.add_argument("--out", help="also write the figures as JSON here")
    a = p.parse_args(argv)
    import torch

    if not torch.cuda.is_available():
        print("gpu-unet: no CUDA device here; run it on a GPU machine")
        return 0
    device = torch.device("cuda")
    rows = []
    base = sd21_base_unet().eval().requires_grad_(False)
    for dtype in (torch.float16, torch.bfloat16):
        unet = base.to(device, dtype)
        for b in a.batches:
            x = torch.randn(2 * b, 4, 64, 64, device=device, dtype=dtype)
            t = torch.full((2 * b,), 450, device=device)
            ctx = torch.randn(2 * b, 77, 1024, device=device, dtype=dtype)
            with torch.inference_mode():
                for _ in range(3):
                    unet(x, t, encoder_hidden_states=ctx)
                torch.cuda.synchronize()
                started = time.perf_counter()
                for _ in range(a.iters):
                    unet(x, t, encoder_hidden_states=ctx)
                torch.cuda.synchronize()
            ms = (time.perf_counter() - started) / a.iters * 1000
            rows.append(
                {
                    "dtype": str(dtype).removeprefix("torch."),
                    "batch": b,
                    "ms_per_pass": ms,
                    "frames_per_s": b / ms * 1000,
                }
            )
            print(
                f"  {rows[-1]['dtype']:8s} batch {b:3d}: {ms:7.2f} ms/pass  "
                f"{rows[-1]['frames_per_s']:8.1f} frames/s"
            )
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"device": torch.cuda.get_device_name(), "rows": rows}, f, indent=2)
    return 0
