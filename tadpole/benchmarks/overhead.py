"""Service overhead: frames/s through gRPC against calling the same scorer in-process
(tiny diffusion model, batches of 32). Runs alternate, A B A B, and medians are compared.

    tadpole bench overhead [--batch 32] [--rounds 5] [--calls 10] [--size 64] [--model DIR]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tadpole bench overhead",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--batch", type=int, default=32, help="frames per call (default: %(default)s)")
    p.add_argument(
        "--rounds",
        type=int,
        default=5,
        help="alternating timed rounds of each (default: %(default)s)",
    )
    p.add_argument("--calls", type=int, default=10, help="batches per timed round")
    p.add_argument("--size", type=int, default=64, help="frame side in pixels")
    p.add_argument("--model", help="diffusers folder (default: a fresh tiny model)")
    a = p.parse_args(argv)

    from tadpole.benchmarks.common import served
    from tadpole.client import RewardClient
    from tadpole.server.diffusion import DiffusionScorer
    from tadpole.server.scorer import ScoreJob
    from tadpole.server.tiny import make_tiny_model

    with tempfile.TemporaryDirectory() as tmp:
        model = a.model or str(make_tiny_model(f"{tmp}/tiny"))
        scorer = DiffusionScorer(model)
        frames = np.random.default_rng(0).integers(
            0, 256, (a.batch, a.size, a.size, 3), dtype=np.uint8
        )
        seeds = np.arange(a.batch, dtype=np.uint64)

        def local() -> None:
            scorer.score([ScoreJob(frames, "a person standing", seeds)])

        with served(
            "--scorer", "diffusion", "--model", model, "--max-batch", str(a.batch)
        ) as address:
            client = RewardClient(address)

            def remote() -> None:
                client.score(frames, "a person standing", seeds)

            local()  # warm both paths
            remote()
            rates: dict[str, list[float]] = {"in-process": [], "gRPC": []}
            for _ in range(a.rounds):
                for name, fn in (("in-process", local), ("gRPC", remote)):
                    started = time.perf_counter()
                    for _ in range(a.calls):
                        fn()
                    rates[name].append(a.calls * a.batch / (time.perf_counter() - started))
            client.close()
    med = {k: statistics.median(v) for k, v in rates.items()}
    print(
        f"service overhead: tiny model ({scorer.info.resolution}px, {scorer.info.device}), "
        f"batches of {a.batch} {a.size}x{a.size} frames, median of {a.rounds} rounds"
    )
    print(f"  in-process: {med['in-process']:8.1f} frames/s")
    print(f"  gRPC:       {med['gRPC']:8.1f} frames/s")
    print(f"  ratio:      {med['gRPC'] / med['in-process']:8.3f} (target >= 0.9)")
    return 0
