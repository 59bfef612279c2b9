"""`tadpole explain FRAME.png --prompt ...`: why a frame scored as it did, as PNG strips.

For each image and each noise level it writes one strip, `<out>/<stem>-t<level>.png`: the input
(resized to the model's resolution), the noised frame x_t, the model's denoised prediction with
the prompt, the one without it, and the difference map (where the text conditioning changed
the prediction; scaled to the strip's maximum, which the label gives). It asks a running server
(`--server`, the Explain RPC) or explains in this process (`--model DIR` or `--scorer mock`)
through the same validation and batcher a server uses (`tadpole.server.explain`). The mock
scorer's strips are synthetic and say so.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_NOISE_LEVELS = (100, 300, 500, 700)
"""Noise levels of the strips unless --noise-levels says otherwise (the reward's: 400-500)."""


def build_parser() -> argparse.ArgumentParser:
    """The `tadpole explain` parser (imports nothing heavy)."""
    from tadpole.config import ArgumentParser

    p = ArgumentParser(
        prog="tadpole explain",
        description="Write, per image and noise level, a PNG strip: input, noised frame, "
        "denoised prediction with and without the prompt, and their difference map.",
    )
    p.add_argument("images", nargs="+", help="image files (PNG, JPEG, ...)")
    p.add_argument("--prompt", required=True, help="text prompt, e.g. 'a person standing'")
    p.add_argument(
        "--noise-levels",
        type=int,
        nargs="+",
        default=list(DEFAULT_NOISE_LEVELS),
        help="noise levels t, one strip each (default: "
        f"{' '.join(map(str, DEFAULT_NOISE_LEVELS))})",
    )
    p.add_argument("--server", help="explain on a running server at HOST:PORT")
    p.add_argument("--model", help="explain in this process with a diffusers folder or Hub id")
    p.add_argument("--scorer", choices=["mock"], help="explain in-process with the mock scorer")
    p.add_argument("--out", default=".", help="folder for the strips (default: .)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first image; +1 per image")
    p.add_argument("--device", default="auto", help="device for --model (default: auto)")
    p.add_argument("--dtype", default="auto", choices=["auto", "float32", "bfloat16", "float16"])
    p.add_argument("--timeout", type=float, default=120.0, help="seconds per request")
    p.add_argument("--token", help="bearer token for --server (default: $TADPOLE_TOKEN)")
    p.add_argument("--tls-ca", help="connect to --server over TLS, verified against this CA file")
    return p


def explain_request(frame: np.ndarray, prompt: str, levels: list[int], seed: int) -> Any:
    """The ExplainRequest of one (H, W, 3) uint8 frame."""
    from tadpole.protos import reward_pb2

    batch = np.ascontiguousarray(frame[None], np.uint8)
    return reward_pb2.ExplainRequest(
        prompt=prompt,
        frames=batch.tobytes(),
        shape=list(batch.shape),
        seeds=[seed],
        noise_levels=levels,
    )


class LocalExplainer:
    """Explains in this process through a `ScoringCore`: the server's validation and batcher."""

    def __init__(self, scorer: Any):
        from tadpole.common.serve_config import ServeConfig
        from tadpole.server.service import ScoringCore

        self.core = ScoringCore(scorer, ServeConfig(max_delay_ms=0.0))

    def __call__(self, request: Any) -> Any:
        from tadpole.server.explain import explain_call, explain_response

        plan, future = explain_call(self.core, request, None)
        return explain_response(self.core, plan, future.result())

    def close(self) -> None:
        self.core.close()


def strip(frame: np.ndarray, e: dict[str, np.ndarray], label: dict[str, Any]) -> Any:
    """One PIL strip: input | noised | cond | uncond | difference, R x R panels, labelled."""
    from PIL import Image, ImageDraw

    r = e["cond"].shape[0]
    diff = e["difference"]
    top = float(diff.max())
    heat = (diff / top if top > 0 else diff) * 255.0
    heat_rgb = np.stack([heat, heat * 0.55, 255.0 - heat], axis=-1).round().astype(np.uint8)
    source = Image.fromarray(frame).convert("RGB").resize((r, r), Image.Resampling.BILINEAR)
    panels = [source, *(Image.fromarray(e[k]) for k in ("noised", "cond", "uncond"))]
    panels.append(Image.fromarray(heat_rgb))
    names = [
        "input",
        f"noised t={label['t']}",
        "cond",
        "uncond",
        f"diff max {top:.2g}",
    ]
    band = 14
    out = Image.new("RGB", (5 * r, r + band * (2 if label["synthetic"] else 1)), "white")
    draw = ImageDraw.Draw(out)
    for i, (panel, name) in enumerate(zip(panels, names, strict=True)):
        out.paste(panel, (i * r, band))
        draw.text((i * r + 2, 1), name, fill="black")
    if label["synthetic"]:
        draw.text((2, r + band + 1), "SYNTHETIC: mock scorer, no model", fill="red")
    return out


def run(args: argparse.Namespace) -> int:
    """Explain every image; one line per strip written."""
    from tadpole.cli import _BadImage, _load_image
    from tadpole.server.explain import decode_explanation

    chosen = sum(x is not None for x in (args.server, args.model)) + (args.scorer == "mock")
    if chosen != 1:
        return _fail("give exactly one of --server HOST:PORT, --model DIR or --scorer mock")
    try:
        images = [_load_image(p) for p in args.images]
    except _BadImage as e:
        return _fail(str(e))
    call, close = _explainer(args)
    if call is None:
        return 2 if close is None else int(close)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        for i, (path, frame) in enumerate(zip(args.images, images, strict=True)):
            response = call(explain_request(frame, args.prompt, args.noise_levels, args.seed + i))
            if response is None:
                return 1
            if response.synthetic and i == 0:
                print(f"tadpole explain: {response.note}")
            for cell in response.explanations:
                arrays = decode_explanation(cell, response.resolution)
                name = out / f"{Path(path).stem}-t{cell.noise_level}.png"
                label = {"t": cell.noise_level, "synthetic": response.synthetic}
                strip(frame, arrays, label).save(name)
                top = float(arrays["difference"].max())
                print(
                    f"{name}\tt={cell.noise_level}\treward={cell.reward:.6f}"
                    f"\talign={cell.align:.6g}\trec={cell.rec:.6g}\tmax_diff={top:.4f}"
                )
    finally:
        if callable(close):
            close()
    return 0


def _explainer(args: argparse.Namespace) -> tuple[Any, Any]:
    """(request -> response or None, close) for --server or in-process; (None, code) on error."""
    if args.server:
        import grpc

        from tadpole.client import client_from_flags

        try:
            client = client_from_flags(
                args.server, token=args.token, tls_ca=args.tls_ca, timeout_s=args.timeout
            )
        except ValueError as e:
            return None, _fail(str(e))

        def remote(request: Any) -> Any:
            try:
                return client.stub.Explain(
                    request, timeout=args.timeout, metadata=client.metadata, wait_for_ready=True
                )
            except grpc.RpcError as e:
                _fail(f"{args.server} answered {e.code().name}: {e.details()}")
                return None

        return remote, client.close
    from tadpole.common.status import InvalidRequest, Unsupported
    from tadpole.server.models import ModelNotFoundError, offline

    offline()
    try:
        if args.scorer == "mock":
            from tadpole.server.mock import MockScorer

            scorer: Any = MockScorer()
        else:
            from tadpole.server.diffusion import DiffusionScorer
            from tadpole.server.models import check_device_dtype

            check_device_dtype(args.device, args.dtype)
            scorer = DiffusionScorer(args.model, device=args.device, dtype=args.dtype)
    except (ModelNotFoundError, ValueError) as e:
        return None, _fail(str(e))
    local = LocalExplainer(scorer)

    def here(request: Any) -> Any:
        try:
            return local(request)
        except (InvalidRequest, Unsupported) as e:
            _fail(str(e))
            return None

    return here, local.close


def _fail(message: str) -> int:
    print(f"tadpole explain: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
