"""Ray's overhead: the same short job as local processes and on a Ray cluster, alternating.

    tadpole bench ray [--steps 600] [--actors 2] [--rounds 3] [--idle-s 10]

Each round runs `tadpole run` with the mock scorer on cartpole-swingup twice, locally and with
`--ray`, in alternating order (Ray first in even rounds, local first in odd ones), so drift
in the machine's load falls on both sides alike. Each Ray job gets a one-node Ray cluster of
its own (tadpole.benchmarks.local_ray: own temp dir, ports and token; it stops only what it
started, so a Ray cluster of yours keeps running), started before the job and stopped after
it, so the local jobs never run beside idle Ray daemons.

Throughput is env steps/s over the training episodes the learner received (metrics.csv: the
time between the first and the last training episode), so start-up is not in it. Printed: each
job's rate, its wall time and the load average before it; the per-round ratio Ray / local,
and the median and range of those ratios; and what Ray's own daemons (GCS, raylet, agents,
monitors; not the job's processes) cost in CPU, idle and during the job, in cores and as a
share of this machine's cores.
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from tadpole.benchmarks.local_ray import LocalRay, RayStartError, cpu_seconds, ray_daemon_pids


def job_argv(run_dir: Path, steps: int, actors: int) -> list[str]:
    return [
        sys.executable,
        "-m",
        "tadpole",
        "run",
        "--scorer",
        "mock",
        "--task",
        "cartpole-swingup",
        "--steps",
        str(steps),
        "--actors",
        str(actors),
        "--episode-steps",
        "40",
        "--checkpoint-every",
        "100000",
        "--run-dir",
        str(run_dir),
        "--no-progress",
        "--set",
        "seed_steps=200",
        "batch_size=32",
        "num_samples=64",
        "num_elites=8",
        "iterations=2",
        "updates_per_step=0.25",
    ]


def throughput(run_dir: Path) -> tuple[float, float]:
    """(env steps/s, seconds) over the training episodes the learner received."""
    with open(run_dir / "metrics.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["kind"] == "train"]
    if len(rows) < 2:
        return float("nan"), float("nan")
    t0, t1 = float(rows[0]["time"]), float(rows[-1]["time"])
    s0, s1 = int(float(rows[0]["env_steps"])), int(float(rows[-1]["env_steps"]))
    return (s1 - s0) / max(t1 - t0, 1e-9), t1 - t0


class JobFailed(RuntimeError):
    pass


def run_job(argv: list[str], env: dict[str, str]) -> float:
    """Run a job to its end; its wall seconds. JobFailed with the end of its output."""
    start = time.monotonic()
    out = subprocess.run(argv, env=env, capture_output=True, text=True)
    if out.returncode != 0:
        raise JobFailed(f"the job failed ({out.returncode}):\n{(out.stdout + out.stderr)[-3000:]}")
    return time.monotonic() - start


@dataclass
class Row:
    kind: str  # "local" or "ray"
    rate: float  # env steps/s
    span: float  # seconds of training episodes
    wall: float  # the job's wall seconds, start and stop included
    load: float  # 1-minute load average before the job
    idle_cores: float = float("nan")  # Ray's daemons, idle (ray only)
    job_cores: float = float("nan")  # Ray's daemons during the job (ray only)


def ray_round(cmd: list[str], env: dict[str, str], cpus: int, idle_s: float) -> Row:
    """One job on a Ray cluster of its own, with the daemons' CPU idle and during the job."""
    with LocalRay(base_env=env) as cluster:
        cluster.start_node(cpus=cpus, head=True)
        daemons = ray_daemon_pids(cluster)
        c0, t0 = cpu_seconds(daemons), time.monotonic()
        time.sleep(idle_s)  # the daemons alone: what Ray costs before any work
        idle = (cpu_seconds(daemons) - c0) / (time.monotonic() - t0)
        load = os.getloadavg()[0]
        c1 = cpu_seconds(daemons)
        wall = run_job([*cmd, "--ray", cluster.address], cluster.env)
        during = (cpu_seconds(daemons) - c1) / wall
    return Row("ray", *throughput_of(cmd), wall, load, idle, during)


def throughput_of(cmd: list[str]) -> tuple[float, float]:
    return throughput(Path(cmd[cmd.index("--run-dir") + 1]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="tadpole bench ray",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--steps", type=int, default=600, help="env steps per job")
    parser.add_argument("--actors", type=int, default=2, help="actor processes")
    parser.add_argument("--rounds", type=int, default=3, help="local/Ray pairs, alternating")
    parser.add_argument(
        "--idle-s",
        type=float,
        default=10.0,
        help="seconds Ray's daemons are measured idle before each Ray job",
    )
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.steps < 1 or args.actors < 1:
        parser.error("--rounds, --steps and --actors must be >= 1")
    env = {**os.environ}
    env.setdefault("MUJOCO_GL", "egl")
    cores = os.cpu_count() or 1
    print(
        f"tadpole bench ray: {args.rounds} rounds of {args.steps} env steps, {args.actors} "
        f"actors, mock scorer; {cores} cores, load {os.getloadavg()[0]:.2f}",
        flush=True,
    )
    rows: list[Row] = []
    try:
        with tempfile.TemporaryDirectory(prefix="tadpole-bench-ray-") as tmp:
            for r in range(args.rounds):
                order = ("ray", "local") if r % 2 == 0 else ("local", "ray")
                for kind in order:
                    cmd = job_argv(Path(tmp) / f"{kind}-{r}", args.steps, args.actors)
                    if kind == "ray":
                        row = ray_round(cmd, env, 2 + args.actors, args.idle_s)
                    else:
                        load = os.getloadavg()[0]
                        wall = run_job(cmd, env)
                        row = Row("local", *throughput_of(cmd), wall, load)
                    rows.append(row)
                    extra = (
                        (
                            f"; Ray's daemons {row.idle_cores:.2f} cores idle, "
                            f"{row.job_cores:.2f} during the job"
                        )
                        if kind == "ray"
                        else ""
                    )
                    print(
                        f"{kind:>5} round {r}: {row.rate:6.1f} env steps/s over {row.span:5.1f} s "
                        f"of episodes; job {row.wall:5.1f} s wall; load {row.load:.2f}{extra}",
                        flush=True,
                    )
    except RayStartError as e:
        print(f"tadpole bench ray: Ray did not start: {e}", file=sys.stderr)
        return 1
    except JobFailed as e:
        print(f"tadpole bench ray: {e}", file=sys.stderr)
        return 1
    print(summary(rows, cores))
    return 0


def summary(rows: list[Row], cores: int) -> str:
    local = [r for r in rows if r.kind == "local"]
    on_ray = [r for r in rows if r.kind == "ray"]
    ratios = [b.rate / a.rate for a, b in zip(local, on_ray, strict=True)]
    idle = statistics.median(r.idle_cores for r in on_ray)
    busy = statistics.median(r.job_cores for r in on_ray)
    return (
        f"Ray / local env steps/s: median {statistics.median(ratios):.2f}, range "
        f"{min(ratios):.2f}-{max(ratios):.2f} over {len(ratios)} alternating rounds "
        f"(1 = no overhead; local median {statistics.median(r.rate for r in local):.1f}, Ray "
        f"{statistics.median(r.rate for r in on_ray):.1f} env steps/s)\n"
        f"Ray's own daemons: {idle:.2f} cores idle, {busy:.2f} during a job (median): "
        f"{100 * idle / cores:.0f}% and {100 * busy / cores:.0f}% of this machine's {cores} cores; "
        f"load average now {os.getloadavg()[0]:.2f}"
    )


if __name__ == "__main__":
    raise SystemExit(main())
