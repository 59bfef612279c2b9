"""Variance reduction: the reward's standard deviation across seeds for one fixed frame,
K = 1 noise draw against K = 4 averaged draws, on the tiny model.

    tadpole bench noise-samples [--seeds 64] [--model DIR]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tadpole bench noise-samples",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--seeds",
        type=int,
        default=64,
        help="seeds the reward's spread is taken over (default: %(default)s)",
    )
    p.add_argument("--model", help="diffusers folder (default: a fresh tiny model)")
    a = p.parse_args(argv)

    from tadpole.server.diffusion import DiffusionScorer
    from tadpole.server.scorer import ScoreJob
    from tadpole.server.tiny import make_tiny_model

    with tempfile.TemporaryDirectory() as tmp:
        scorer = DiffusionScorer(a.model or str(make_tiny_model(f"{tmp}/tiny")))
        frame = np.random.default_rng(0).integers(0, 256, (1, 64, 64, 3), dtype=np.uint8)
        frames = np.repeat(frame, a.seeds, axis=0)
        seeds = np.arange(a.seeds, dtype=np.uint64)
        print(f"noise samples: one fixed frame, {a.seeds} seeds, tiny model")
        stds = {}
        for k in (1, 4):
            started = time.perf_counter()
            terms = scorer.score([ScoreJob(frames, "a person standing", seeds, noise_samples=k)])[0]
            took = time.perf_counter() - started
            stds[k] = float(terms.reward.std())
            print(
                f"  K={k}: reward mean {terms.reward.mean():.4f}  std {stds[k]:.4f}  "
                f"({a.seeds / took:.1f} frames/s)"
            )
    print(f"  std ratio K=4/K=1: {stds[4] / stds[1]:.3f} (1/sqrt(4) = 0.5 for independent draws)")
    return 0
