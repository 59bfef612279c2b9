"""Benchmarks that print figures (`tadpole bench NAME`). They are not timed tests.

Ratios are measured side by side in one run, since the machine is shared and noisy.
"""

from __future__ import annotations

import importlib

BENCHMARKS = {
    "batching": "tadpole.benchmarks.batching",
    "overhead": "tadpole.benchmarks.overhead",
    "per-frame": "tadpole.benchmarks.per_frame",
    "scoring-core": "tadpole.benchmarks.scoring_core",
    "noise-samples": "tadpole.benchmarks.noise_samples",
    "gpu-unet": "tadpole.benchmarks.gpu_unet",
    "video": "tadpole.benchmarks.video",
    "actor": "tadpole.benchmarks.actor",
    "learner": "tadpole.benchmarks.learner",
    "act-burst": "tadpole.benchmarks.act_burst",
    "job": "tadpole.benchmarks.job",
    "ray": "tadpole.benchmarks.ray_overhead",
    "hostile": "tadpole.benchmarks.hostile",
    "soak": "tadpole.benchmarks.soak",
    "real-arch": "tadpole.benchmarks.real_arch",
}


def run(name: str, argv: list[str]) -> int:
    """Run one benchmark (or `all` of the CPU ones) with its own argv."""
    # a GPU; whole runs; minutes of load; real-size models
    heavy = ("gpu-unet", "job", "ray", "hostile", "soak", "real-arch")
    names = [n for n in BENCHMARKS if n not in heavy] if name == "all" else [name]
    for n in names:
        if n not in BENCHMARKS:
            raise SystemExit(f"unknown benchmark {n!r}; choose from {', '.join(BENCHMARKS)}, all")
        module = importlib.import_module(BENCHMARKS[n])
        code = module.main(argv if name != "all" else [])
        if code:
            return code
    return 0
