"""The naive baseline: a per-frame loop (one frame per UNet call, as the authors' code scores)
beside the batched path, with the batch-invariant mode off and on, for the shipped toy model
and a fresh tiny model. Rounds alternate their order, so the shared machine's noise hits every
path alike; figures are medians with their range, and the load average is printed with them.

    tadpole bench per-frame [--batches 2,16] [--rounds 3] [--models toy-cartpole,tiny]
        [--threads 1]

Per model and batch size B: frames/s of B one-frame calls and of one B-frame call, each with
the mode off ("plain") and on ("invariant"); the batching gain over the loop; invariant /
plain throughput of the batched path; and whether a frame scores bitwise the same alone and
in the batch with the mode on.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import numpy as np

PROMPT = "a pole pointing up"


def _spread(values: list[float]) -> str:
    return f"{statistics.median(values):7.2f} ({min(values):.2f}-{max(values):.2f})"


def measure(model: str, batches: list[int], rounds: int) -> None:
    from tadpole.server.diffusion import DiffusionScorer

    scorers = {m: DiffusionScorer(model, device="cpu", batch_invariant=m) for m in (False, True)}
    side = scorers[False].info.resolution
    rng = np.random.default_rng(0)
    print(f"{model_name(model)} ({side}px frames), {rounds} alternating rounds")
    for b in batches:
        frames = rng.integers(0, 256, (b, side, side, 3), np.uint8)
        seeds = np.arange(b, dtype=np.uint64)

        paths = [
            (m, name, fn)
            for m in (False, True)
            for name, fn in (("loop", per_frame_loop), ("batch", batched))
        ]
        rates: dict[tuple[bool, str], list[float]] = {(m, n): [] for m, n, _ in paths}
        rewards: dict[tuple[bool, str], np.ndarray] = {}
        for r in range(rounds + 1):  # round 0 warms up
            for m, name, fn in paths if r % 2 else paths[::-1]:
                started = time.perf_counter()
                rewards[(m, name)] = fn(scorers[m], frames, seeds)
                if r:
                    rates[(m, name)].append(b / (time.perf_counter() - started))
        print(f"  batch {b}:              per-frame loop       batched   gain over the loop")
        for m in (False, True):
            gains = [x / y for x, y in zip(rates[(m, "batch")], rates[(m, "loop")], strict=True)]
            print(
                f"    {'invariant' if m else 'plain':9s} frames/s: {_spread(rates[(m, 'loop')])}"
                f"  {_spread(rates[(m, 'batch')])}  {_spread(gains)}x"
            )
        cost = [x / y for x, y in zip(rates[(True, "batch")], rates[(False, "batch")], strict=True)]
        equal = np.array_equal(rewards[(True, "loop")], rewards[(True, "batch")])
        print(f"    invariant / plain, batched: {_spread(cost)} (target >= 0.87)")
        print(f"    invariant: batch and per-frame rewards bitwise equal: {equal}")
    print(f"  load average: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")


def per_frame_loop(scorer, frames: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """Rewards of one UNet call per frame."""
    from tadpole.server.scorer import ScoreJob

    return np.concatenate(
        [
            scorer.score([ScoreJob(frames[i : i + 1], PROMPT, seeds[i : i + 1])])[0].reward
            for i in range(len(frames))
        ]
    )


def batched(scorer, frames: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """Rewards of one call for the whole batch."""
    from tadpole.server.scorer import ScoreJob

    return scorer.score([ScoreJob(frames, PROMPT, seeds)])[0].reward


def model_name(model: str) -> str:
    return "toy-cartpole" if model.rstrip("/").endswith("toy-cartpole") else "tiny model"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tadpole bench per-frame",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--batches", default="2,16", help="batch sizes, comma-separated")
    p.add_argument("--rounds", type=int, default=3, help="alternating timed rounds")
    p.add_argument("--models", default="toy-cartpole,tiny", help="toy-cartpole, tiny, or both")
    p.add_argument("--threads", type=int, default=1, help="torch threads (the job's budget: 1)")
    a = p.parse_args(argv)
    import torch

    from tadpole.models import TOY_CARTPOLE
    from tadpole.server.tiny import make_tiny_model

    torch.set_num_threads(a.threads)
    batches = [int(x) for x in a.batches.split(",")]
    print(f"per-frame loop vs batched scoring, CPU, {a.threads} torch thread(s)")
    with tempfile.TemporaryDirectory() as tmp:
        for name in a.models.split(","):
            if name not in ("toy-cartpole", "tiny"):
                raise SystemExit(f"--models: unknown {name!r}; choose toy-cartpole, tiny")
            model = str(TOY_CARTPOLE) if name == "toy-cartpole" else str(make_tiny_model(tmp))
            measure(model, batches, a.rounds)
    return 0
