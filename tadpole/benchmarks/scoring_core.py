"""The image path of this tree against an earlier revision's, side by side in ONE process.

Exports `git archive REV tadpole` to a temporary folder as the package `tadpole_rev`, builds
both DiffusionScorers on the same tiny model, and scores the same batches alternately (A B,
B A, ...), so the shared machine's noise hits both alike. Prints frames/s medians, their
ratio, and whether the rewards are bitwise equal (they are when both revisions share the
scoring code's numerics, e.g. the same `invariant.py`).

    tadpole bench scoring-core --rev a60a62d~1 [--batch 32] [--rounds 8] [--model DIR]
"""

from __future__ import annotations

import argparse
import importlib
import re
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path

import numpy as np


def _export(rev: str, out: Path) -> None:
    """The revision's tadpole/ as out/tadpole_rev, its imports renamed to match."""
    repo = Path(__file__).resolve().parents[2]
    data = subprocess.run(
        ["git", "-C", str(repo), "archive", rev, "tadpole"], check=True, capture_output=True
    ).stdout
    with tarfile.open(fileobj=BytesIO(data)) as tar:
        tar.extractall(out, filter="data")
    (out / "tadpole").rename(out / "tadpole_rev")
    pattern = re.compile(r"\b(from|import) tadpole\b")
    for path in (out / "tadpole_rev").rglob("*.py"):
        path.write_text(pattern.sub(r"\1 tadpole_rev", path.read_text()))
    here = Path(importlib.import_module("tadpole.protos").__file__ or "").parent
    for stub in here.glob("*_pb2*.py"):  # generated, not in git
        (out / "tadpole_rev" / "protos" / stub.name).write_text(stub.read_text())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tadpole bench scoring-core",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--rev", required=True, help="the earlier revision, e.g. a60a62d~1")
    p.add_argument("--batch", type=int, default=32, help="frames per call (default: %(default)s)")
    p.add_argument(
        "--rounds",
        type=int,
        default=8,
        help="alternating timed rounds of each (default: %(default)s)",
    )
    p.add_argument("--model", help="diffusers folder (default: a fresh tiny model)")
    a = p.parse_args(argv)

    import torch

    from tadpole.server.diffusion import DiffusionScorer
    from tadpole.server.scorer import ScoreJob
    from tadpole.server.tiny import make_tiny_model

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        _export(a.rev, Path(tmp) / "rev")
        sys.path.insert(0, str(Path(tmp) / "rev"))
        old_scorer = importlib.import_module("tadpole_rev.server.diffusion").DiffusionScorer
        old_job = importlib.import_module("tadpole_rev.server.scorer").ScoreJob
        model = a.model or str(make_tiny_model(Path(tmp) / "tiny"))
        sides = {
            "rev": (old_scorer(model, device="cpu"), old_job),
            "now": (DiffusionScorer(model, device="cpu"), ScoreJob),
        }
        frames = np.random.default_rng(0).integers(0, 256, (a.batch, 64, 64, 3), np.uint8)
        times: dict[str, list[float]] = {"rev": [], "now": []}
        equal = True
        for r in range(a.rounds + 1):  # round 0 warms up
            seeds = np.arange(a.batch, dtype=np.uint64) + 1000 * r
            rewards = {}
            for name in ("rev", "now") if r % 2 else ("now", "rev"):
                scorer, job = sides[name]
                started = time.perf_counter()
                rewards[name] = scorer.score([job(frames, "a person standing", seeds)])[0].reward
                if r:
                    times[name].append(time.perf_counter() - started)
            equal &= bool(np.array_equal(rewards["rev"], rewards["now"]))
    rev, now = (a.batch / statistics.median(times[k]) for k in ("rev", "now"))
    print(f"image path, tiny SD at 64x64, batch {a.batch}, 1 torch thread, {a.rounds} rounds")
    print(f"  {a.rev}: {rev:.2f} frames/s   this tree: {now:.2f} frames/s   ratio {now / rev:.3f}")
    print(f"  rewards bitwise equal: {equal}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
