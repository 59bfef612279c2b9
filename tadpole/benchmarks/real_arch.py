"""Real architectures on the CPU: s/frame, peak RSS and batch-invariance shift, mode off and on.

`tadpole bench real-arch` scores random frames with random-weight models of real shape:

- real-width: the `real-width` make-tiny-model size (SD 2.1's widths, one layer per block,
  8x8 latents), loaded from its folder as a server loads it;
- sd21-unet (`--models real-width,sd21-unet`): SD 2.1-base's exact UNet (865M parameters) and
  VAE at 512 px, built in memory with random weights, plus a one-layer 1024-wide text
  encoder (the prompt is encoded once and cached, so its size does not count per frame).

Each (model, dtype, batch-invariant mode) runs in its own process, so peak RSS is its own.
Per run: one frame alone, then the same frame (same seed) first in a batch of `--frames`,
then `--repeats` more times; s/frame is the median repeat's time per frame ("first": the
first batch's, which with the mode on also pays for checking, once per op and shape, which
ops may run whole), the shift is |reward alone - reward in the batch|.
Heavy: the full-size UNet at 512 px takes minutes per frame on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MODELS = ("real-width", "sd21-unet")


def _random_sd21(dtype_name: str, batch_invariant: bool, device: str = "cpu"):
    """SD 2.1-base's UNet and VAE with random weights, built in `dtype` with no fp32 copy."""
    import torch
    from diffusers import AutoencoderKL, DDPMScheduler, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

    from tadpole.server.diffusion import DiffusionScorer
    from tadpole.server.model_parts import ClipTextEncoder
    from tadpole.server.tiny import _byte_level_vocab

    dtype = getattr(torch, dtype_name)
    with torch.device("meta"):
        unet = UNet2DConditionModel(
            sample_size=64,
            cross_attention_dim=1024,
            attention_head_dim=(5, 10, 20, 20),
            use_linear_projection=True,
        )
        vae = AutoencoderKL(
            down_block_types=("DownEncoderBlock2D",) * 4,
            up_block_types=("UpDecoderBlock2D",) * 4,
            block_out_channels=(128, 256, 512, 512),
            layers_per_block=2,
            latent_channels=4,
            sample_size=512,
        )
    g = torch.Generator().manual_seed(0)
    modules: list[torch.nn.Module] = [unet, vae]  # type: ignore[list-item]
    for module in modules:
        module.to_empty(device="cpu").to(dtype)
        with torch.no_grad():
            for name, p in module.named_parameters():
                if p.dim() >= 2:  # fan-in scaled, so activations stay O(1) through the net
                    p.copy_(torch.randn(p.shape, generator=g) / p[0].numel() ** 0.5)
                elif name.endswith("weight"):  # norms
                    p.fill_(1.0)
                else:
                    p.zero_()
    vocab = _byte_level_vocab()
    text = CLIPTextModel(
        CLIPTextConfig(
            vocab_size=len(vocab),
            hidden_size=1024,
            intermediate_size=4096,
            num_hidden_layers=1,
            num_attention_heads=16,
            max_position_embeddings=77,
            bos_token_id=vocab["<|startoftext|>"],
            eos_token_id=vocab["<|endoftext|>"],
            pad_token_id=vocab["<|endoftext|>"],
        )
    ).to(dtype)
    encoder = ClipTextEncoder.__new__(ClipTextEncoder)
    encoder.model = text.eval().requires_grad_(False).to(device)
    encoder.tokenizer = CLIPTokenizer(vocab=vocab, merges=[], model_max_length=77)
    encoder.device = torch.device(device)
    scheduler = DDPMScheduler(beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012)
    return DiffusionScorer.from_modules(
        unet,
        vae,
        scheduler,
        encoder,
        name="SD 2.1-base UNet + VAE (random)",
        device=device,
        dtype=dtype_name,  # type: ignore[arg-type]
        batch_invariant=batch_invariant,
    )


def _one(model: str, folder: str, dtype: str, invariant: bool, frames: int, repeats: int) -> dict:
    """One measurement, in this process: a frame alone, then first in a batch of `frames`,
    1 + `repeats` times (the first batch of a shape is not the steady cost)."""
    import numpy as np

    from tadpole.server.diffusion import DiffusionScorer
    from tadpole.server.scorer import ScoreJob

    t0 = time.perf_counter()
    if model == "sd21-unet":
        scorer = _random_sd21(dtype, invariant)
    else:
        scorer = DiffusionScorer(folder, device="cpu", dtype=dtype, batch_invariant=invariant)  # type: ignore[arg-type]
    load_s = time.perf_counter() - t0
    side = scorer.resolution
    batch = np.random.default_rng(0).integers(0, 256, (frames, side, side, 3), dtype=np.uint8)
    seeds = np.arange(frames, dtype=np.uint64) + 7
    prompt = "a person standing"
    alone = scorer.score([ScoreJob(batch[:1], prompt, seeds[:1])])[0]  # also the warm-up
    per_frame = []
    for _ in range(1 + repeats):
        t0 = time.perf_counter()
        together = scorer.score([ScoreJob(batch, prompt, seeds)])[0]
        per_frame.append((time.perf_counter() - t0) / frames)
    return {
        "model": model,
        "dtype": dtype,
        "invariant": invariant,
        "load_s": load_s,
        "s_per_frame": statistics.median(per_frame[1:]),
        "first_s_per_frame": per_frame[0],
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
        "shift": float(abs(alone.reward[0] - together.reward[0])),
        "reward": float(alone.reward[0]),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tadpole bench real-arch", description=__doc__)
    parser.add_argument("--models", default="real-width", help=f"comma list of {MODELS}")
    parser.add_argument("--dtypes", default="float32,bfloat16", help="comma list of dtypes")
    parser.add_argument("--modes", default="off,on", help="batch-invariant modes: off,on")
    parser.add_argument("--frames", type=int, default=2, help="frames in the batch (>= 2)")
    parser.add_argument(
        "--repeats", type=int, default=3, help="timed batches after the first (median)"
    )
    parser.add_argument("--model-dir", help="an existing real-width model folder to reuse")
    parser.add_argument(
        "--one",
        nargs=4,
        metavar=("MODEL", "FOLDER", "DTYPE", "MODE"),
        help="internal: measure one combination in this process (the parent runs each so)",
    )
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    if args.frames < 2:
        parser.error("--frames must be at least 2 (a batch to compare a lone frame with)")
    if args.one:
        model, folder, dtype, mode = args.one
        result = _one(model, folder, dtype, mode == "on", args.frames, args.repeats)
        print(json.dumps(result), flush=True)
        return 0
    from tadpole.server.models import offline

    offline()
    models = [m for m in args.models.split(",") if m]
    for m in models:
        if m not in MODELS:
            parser.error(f"unknown model {m!r}; choose from {', '.join(MODELS)}")
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.model_dir
        if folder is None and "real-width" in models:
            from tadpole.server.tiny import make_tiny_model

            folder = str(make_tiny_model(Path(tmp) / "real-width", size="real-width"))
        print(
            f"{'model':<11} {'dtype':<9} {'invariant':<9} {'s/frame':>8} {'first':>7} "
            f"{'peak RSS':>9} {'shift':>9}  load",
            flush=True,
        )
        rows = []
        for model in models:
            for dtype in args.dtypes.split(","):
                for mode in args.modes.split(","):
                    cmd = [sys.executable, "-m", "tadpole.benchmarks.real_arch"]
                    cmd += ["--frames", str(args.frames), "--repeats", str(args.repeats)]
                    cmd += ["--one", model, folder or "-"]
                    cmd += [dtype, mode]
                    out = subprocess.run(cmd, capture_output=True, text=True)
                    if out.returncode:
                        print(f"{model} {dtype} {mode}: failed\n{out.stderr[-2000:]}")
                        return 1
                    r = json.loads(out.stdout.strip().splitlines()[-1])
                    rows.append(r)
                    print(
                        f"{model:<11} {dtype:<9} {mode:<9} {r['s_per_frame']:>8.3f} "
                        f"{r['first_s_per_frame']:>7.3f} {r['peak_rss_gib']:>7.2f} G "
                        f"{r['shift']:>9.2g}  {r['load_s']:.0f} s",
                        flush=True,
                    )
        for model in models:
            for dtype in args.dtypes.split(","):
                pair = {
                    r["invariant"]: r for r in rows if (r["model"], r["dtype"]) == (model, dtype)
                }
                if len(pair) == 2:
                    cost = pair[True]["s_per_frame"] / pair[False]["s_per_frame"]
                    print(f"{model} {dtype}: invariant mode costs {cost:.2f}x s/frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
