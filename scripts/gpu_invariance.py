"""Batch invariance on a GPU: a frame alone vs first in a batch, mode off and on (issue 17).

For the device tool (one short run): builds the real-width random model (SD 2.1's widths,
`tadpole make-tiny-model --size real-width`) and, with --sd21, SD 2.1-base's full UNet + VAE
with random weights; scores one frame alone and the same frame (same seed) first in a
batch of 4, in float32, bfloat16 and float16, with the batch-invariant mode off and on.
Prints one line per case and writes them as JSON to $OUT/gpu_invariance.json if $OUT is set.
Then `tadpole bench gpu-unet` in bfloat16: the SD 2.1-shaped UNet's batched against per-frame
frames/s, invariant mode off and on ($OUT/gpu_unet.json).

    python scripts/gpu_invariance.py [--sd21] [--frames 4] [--batches 1 8 32]
    python scripts/gpu_invariance.py --device cpu --tiny   # the same code, small, on a CPU

Exit code 1 if the invariant mode is not bitwise invariant in some dtype.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sd21", action="store_true", help="also SD 2.1-base's full UNet")
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 8, 32])
    parser.add_argument(
        "--tiny", action="store_true", help="the tiny model and a tiny UNet (a CPU check)"
    )
    args = parser.parse_args()

    import numpy as np
    import torch

    from tadpole.benchmarks.real_arch import _random_sd21
    from tadpole.server.diffusion import DiffusionScorer
    from tadpole.server.models import offline
    from tadpole.server.scorer import ScoreJob
    from tadpole.server.tiny import make_tiny_model

    offline()
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("no CUDA device", file=sys.stderr)
        return 2
    torch.backends.cudnn.benchmark = False  # algorithm by heuristics: one per shape

    def sync() -> None:
        if torch.cuda.is_available():
            torch.cuda.synchronize()

    print(f"device: {torch.cuda.get_device_name() if torch.cuda.is_available() else 'cpu'}")
    results, bad = [], []
    with tempfile.TemporaryDirectory() as tmp:
        size = "tiny" if args.tiny else "real-width"
        folder = str(make_tiny_model(Path(tmp) / "rw", size=size))
        models = [size] + (["sd21-unet"] if args.sd21 else [])
        for model in models:
            for dtype in ("float32", "bfloat16", "float16"):
                for invariant in (False, True):
                    if dtype == "float16" and not args.device.startswith("cuda"):
                        continue
                    if model == "sd21-unet":
                        scorer = _random_sd21(dtype, invariant, args.device)
                    else:
                        scorer = DiffusionScorer(
                            folder,
                            device=args.device,
                            dtype=dtype,  # type: ignore[arg-type]
                            batch_invariant=invariant,
                        )
                    side = scorer.resolution
                    rng = np.random.default_rng(0)
                    frames = rng.integers(0, 256, (args.frames, side, side, 3), dtype=np.uint8)
                    seeds = np.arange(args.frames, dtype=np.uint64) + 7
                    alone = scorer.score([ScoreJob(frames[:1], "a person standing", seeds[:1])])
                    sync()
                    t0 = time.perf_counter()
                    batch = scorer.score([ScoreJob(frames, "a person standing", seeds)])
                    sync()
                    per_frame = (time.perf_counter() - t0) / args.frames
                    shift = float(abs(alone[0].reward[0] - batch[0].reward[0]))
                    row = dict(
                        model=model,
                        dtype=dtype,
                        invariant=invariant,
                        shift=shift,
                        s_per_frame=per_frame,
                        reward=float(alone[0].reward[0]),
                    )
                    results.append(row)
                    print(json.dumps(row), flush=True)
                    if invariant and shift != 0.0:
                        bad.append(row)
                    del scorer
                    if torch.cuda.is_available():
                        torch.cuda.empty_cache()
    out = os.environ.get("OUT")
    if out:
        Path(out, "gpu_invariance.json").write_text(json.dumps(results, indent=1))
    print("NOT bitwise invariant:" if bad else "bitwise invariant in every dtype", bad or "")
    from tadpole.benchmarks.gpu_unet import main as unet_throughput

    dtype = "float32" if args.tiny else "bfloat16"  # no native bf16 on most CPUs: slow there
    unet_args = ["--device", args.device, "--dtypes", dtype, "--batches"]
    unet_args += [str(b) for b in args.batches] + (["--tiny", "--iters", "1"] if args.tiny else [])
    unet_throughput(unet_args + (["--out", str(Path(out, "gpu_unet.json"))] if out else []))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
