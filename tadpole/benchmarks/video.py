"""Video rewards: streaming sessions against a naive re-send of every window, over real gRPC.

Per episode step it counts frames sent over the wire (target 1), VAE encodes (target 1) and
UNet windows, and times steps/s, for window sizes n = 1, 2, 4, 8, with the tiny AnimateDiff
model on this machine (default) or the mock. The naive client sends each window's n frames
in its own ScoreClip call, as a client without sessions must. Rounds alternate, A B A B;
medians are reported.

    tadpole bench video [--windows 1 2 4 8] [--stride 1] [--frames 24] [--rounds 3]
                        [--scorer diffusion|mock] [--model DIR]
    tadpole bench video --gpu [--out FILE.json]   # AnimateDiff-shaped model on CUDA
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from functools import partial


def _serve(scorer, n_max: int):
    """A real gRPC server on port 0 with only the video service; (server, address, core)."""
    from tadpole.common.grpc_server import GrpcServer
    from tadpole.common.serve_config import ServeConfig
    from tadpole.common.transport import Slots
    from tadpole.server.video_core import VideoCore
    from tadpole.server.video_service import VIDEO_SERVICE_NAME, add_video_service

    core = VideoCore(scorer, ServeConfig(video_max_window=n_max, max_delay_ms=1.0))
    built = GrpcServer(
        host="127.0.0.1", port=0, guarded=(VIDEO_SERVICE_NAME,), work=Slots("streams", 8), quick=2
    )
    add_video_service(built.grpc, lambda: core)
    port = built.start()
    return built.grpc, f"127.0.0.1:{port}", core


def _counts(core) -> tuple[int, int, int]:
    s = core.stats
    return s.frames_received, s.frames_encoded, s.windows_scored


def _streamed(address: str, frames, n: int, stride: int) -> None:
    from tadpole.video_client import VideoSession

    with VideoSession(address, "a person walking", n, stride, seed=0) as s:
        for frame in frames:
            s.send(frame)
        s.end(timeout_s=600)


def _naive(channel, frames, n: int, stride: int) -> None:
    from tadpole.server.windows import window_schedule
    from tadpole.video_client import score_clip

    for w in window_schedule(len(frames), n, stride):
        clip = frames[w.start : w.stop]
        score_clip(channel, clip, "a person walking", w.length, w.length, seed=w.stop)


def cpu_main(a: argparse.Namespace) -> int:
    import grpc
    import numpy as np

    from tadpole.server.mock import MockScorer
    from tadpole.server.video import MockVideoScorer, VideoDiffusionScorer, make_tiny_video_model

    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (a.frames, a.size, a.size, 3), dtype=np.uint8)
    with tempfile.TemporaryDirectory() as tmp:
        scorer: MockScorer | VideoDiffusionScorer
        if a.scorer == "mock":
            scorer = MockVideoScorer()
        else:
            scorer = VideoDiffusionScorer(a.model or str(make_tiny_video_model(f"{tmp}/tiny")))
    server, address, core = _serve(scorer, max(a.windows))
    channel = grpc.insecure_channel(address)
    info = scorer.info
    print(
        f"video rewards: {info.kind} ({info.resolution}px, {info.device}, {info.dtype}), "
        f"episodes of {a.frames} {a.size}x{a.size} frames, stride {a.stride} "
        f"(capped at n), median of {a.rounds} rounds, one client"
    )
    print(f"  {'n':>2} {'path':9} {'wire/step':>9} {'VAE/step':>9} {'UNet/step':>9} {'steps/s':>8}")
    rows = []
    try:
        for n in a.windows:
            stride = min(a.stride, n)
            paths = {
                "streamed": partial(_streamed, address, frames, n, stride),
                "naive": partial(_naive, channel, frames, n, stride),
            }
            for fn in paths.values():  # warm both (new shapes)
                fn()
            rates: dict[str, list[float]] = {k: [] for k in paths}
            per_step: dict[str, tuple[float, ...]] = {}
            for _ in range(a.rounds):
                for name, fn in paths.items():
                    before = _counts(core)
                    started = time.perf_counter()
                    fn()
                    rates[name].append(a.frames / (time.perf_counter() - started))
                    after = _counts(core)
                    per_step[name] = tuple(
                        (y - x) / a.frames for x, y in zip(before, after, strict=True)
                    )
            for name in paths:
                wire, vae, unet = per_step[name]
                rate = statistics.median(rates[name])
                rows.append(
                    {"n": n, "stride": stride, "path": name, "wire_frames_per_step": wire,
                     "vae_encodes_per_step": vae, "unet_windows_per_step": unet,
                     "steps_per_s": rate}
                )  # fmt: skip
                print(f"  {n:>2} {name:9} {wire:9.2f} {vae:9.2f} {unet:9.2f} {rate:8.1f}")
    finally:
        channel.close()
        server.stop(0).wait()
        core.close_all()
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"scorer": info.kind, "rows": rows}, f, indent=2)
    return 0


def animatediff_unet(device):
    """A UNetMotionModel with SD 1.5 + motion adapter v1-5-2's shapes (weights random)."""
    import torch
    from diffusers import MotionAdapter, UNet2DConditionModel, UNetMotionModel

    with torch.device(device):
        base = UNet2DConditionModel(
            sample_size=64,
            block_out_channels=(320, 640, 1280, 1280),
            down_block_types=("CrossAttnDownBlock2D",) * 3 + ("DownBlock2D",),
            up_block_types=("UpBlock2D",) + ("CrossAttnUpBlock2D",) * 3,
            layers_per_block=2,
            cross_attention_dim=768,
            attention_head_dim=8,
        )
        adapter = MotionAdapter(
            block_out_channels=(320, 640, 1280, 1280),
            motion_layers_per_block=2,
            motion_num_attention_heads=8,
            motion_norm_num_groups=32,
            motion_max_seq_length=32,
            use_motion_mid_block=True,
        )
        return UNetMotionModel.from_unet2d(base, adapter)


def gpu_main(a: argparse.Namespace) -> int:
    """CFG passes ([uncond; cond]) of B windows of n frames, 64x64 latents, fp16 and bf16."""
    import torch

    if not torch.cuda.is_available():
        print("video --gpu: no CUDA device here; run it on a GPU machine")
        return 0
    device = torch.device("cuda")
    unet = animatediff_unet(device).eval().requires_grad_(False)
    params = sum(p.numel() for p in unet.parameters()) / 1e6
    print(
        f"AnimateDiff-shaped UNetMotionModel ({params:.0f}M params), {torch.cuda.get_device_name()}"
    )
    rows = []
    for dtype in (torch.float16, torch.bfloat16):
        unet.to(dtype=dtype)
        for n in a.gpu_windows:
            for b in a.batches:
                x = torch.randn(2 * b, 4, n, 64, 64, device=device, dtype=dtype)
                t = torch.full((2 * b,), 550, device=device)
                ctx = torch.randn(2 * b * n, 77, 768, device=device, dtype=dtype)
                with torch.inference_mode():
                    for _ in range(2):
                        unet(x, t, encoder_hidden_states=ctx)
                    torch.cuda.synchronize()
                    started = time.perf_counter()
                    for _ in range(a.iters):
                        unet(x, t, encoder_hidden_states=ctx)
                    torch.cuda.synchronize()
                ms = (time.perf_counter() - started) / a.iters * 1000
                row = {
                    "dtype": str(dtype).removeprefix("torch."),
                    "n": n,
                    "windows": b,
                    "ms_per_pass": ms,
                    "windows_per_s": b / ms * 1000,
                    "window_frames_per_s": b * n / ms * 1000,
                    "peak_gib": torch.cuda.max_memory_allocated() / 2**30,
                }
                rows.append(row)
                print(
                    f"  {row['dtype']:8s} n={n} batch {b:2d}: {ms:7.1f} ms/pass  "
                    f"{row['windows_per_s']:7.1f} windows/s  "
                    f"{row['window_frames_per_s']:7.1f} window-frames/s"
                )
                torch.cuda.reset_peak_memory_stats()
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"device": torch.cuda.get_device_name(), "rows": rows}, f, indent=2)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tadpole bench video",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--windows", type=int, nargs="+", default=[1, 2, 4, 8], help="window sizes n")
    p.add_argument("--stride", type=int, default=1, help="frames between windows (<= n)")
    p.add_argument("--frames", type=int, default=24, help="frames per episode")
    p.add_argument("--size", type=int, default=64, help="frame side in pixels")
    p.add_argument(
        "--rounds",
        type=int,
        default=3,
        help="episodes timed per window size (default: %(default)s)",
    )
    p.add_argument(
        "--scorer",
        choices=["diffusion", "mock"],
        default="diffusion",
        help="video scorer (default: %(default)s)",
    )
    p.add_argument("--model", help="AnimateDiff folder (default: a fresh tiny model)")
    p.add_argument("--gpu", action="store_true", help="time an AnimateDiff-shaped UNet on CUDA")
    p.add_argument("--gpu-windows", type=int, nargs="+", default=[8], help="--gpu: window sizes")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 8], help="--gpu: windows/pass")
    p.add_argument("--iters", type=int, default=10, help="--gpu: timed passes")
    p.add_argument("--out", help="also write the figures as JSON here")
    a = p.parse_args(argv)
    return gpu_main(a) if a.gpu else cpu_main(a)


if __name__ == "__main__":
    raise SystemExit(main())
