"""Ray's overhead: the same short job as local processes and on a Ray cluster, side by side.

    tadpole bench ray [--steps 600] [--actors 2] [--rounds 1]

It starts a one-node Ray cluster on this machine (on 127.0.0.2, loopback), runs `tadpole run`
with the mock scorer on cartpole-swingup locally and with `--ray`, alternating, and prints env
steps/s and frames scored/s of each (from the learner's metrics.csv: env steps received over
the time between the first and last training episode) and their ratio. Ray's overhead is the
ratio; it should be close to 1.
"""

from __future__ import annotations

import argparse
import csv
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RAY = str(Path(sys.executable).with_name("ray"))
NODE_IP = "127.0.0.2"  # Ray rewrites 127.0.0.1 to the host's interface address; this stays


def job_argv(run_dir: Path, steps: int, actors: int) -> list[str]:
    return [sys.executable, "-m", "tadpole", "run", "--scorer", "mock", "--task",
            "cartpole-swingup", "--steps", str(steps), "--actors", str(actors),
            "--episode-steps", "40", "--checkpoint-every", "100000", "--run-dir", str(run_dir),
            "--no-progress", "--set", "seed_steps=200", "batch_size=32", "num_samples=64",
            "num_elites=8", "iterations=2", "updates_per_step=0.25"]  # fmt: skip


def throughput(run_dir: Path) -> tuple[float, float]:
    """(env steps/s, wall seconds) over the training episodes the learner received."""
    with open(run_dir / "metrics.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["kind"] == "train"]
    if len(rows) < 2:
        return float("nan"), float("nan")
    t0, t1 = float(rows[0]["time"]), float(rows[-1]["time"])
    s0, s1 = int(float(rows[0]["env_steps"])), int(float(rows[-1]["env_steps"]))
    return (s1 - s0) / max(t1 - t0, 1e-9), t1 - t0


def run_job(argv: list[str], env: dict[str, str]) -> float:
    start = time.monotonic()
    out = subprocess.run(argv, env=env, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"the job failed ({out.returncode}):\n{out.stdout[-3000:]}")
    return time.monotonic() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tadpole bench ray", description=__doc__)
    parser.add_argument("--steps", type=int, default=600, help="env steps per job")
    parser.add_argument("--actors", type=int, default=2, help="actor processes")
    parser.add_argument("--rounds", type=int, default=1, help="local/Ray pairs to run")
    args = parser.parse_args(argv)
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    env.setdefault("MUJOCO_GL", "egl")
    with socket.socket() as s:
        s.bind((NODE_IP, 0))
        port = s.getsockname()[1]
    start = [RAY, "start", "--head", "--node-ip-address", NODE_IP, "--port", str(port),
             "--num-cpus", str(2 + args.actors), "--object-store-memory", str(80 * 2**20),
             "--include-dashboard=false", "--disable-usage-stats"]  # fmt: skip
    subprocess.run(start, env=env, check=True, capture_output=True)
    rows = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for r in range(args.rounds):
                for kind in ("local", "ray"):
                    run_dir = Path(tmp) / f"{kind}-{r}"
                    cmd = job_argv(run_dir, args.steps, args.actors)
                    if kind == "ray":
                        cmd += ["--ray", f"{NODE_IP}:{port}"]
                    wall = run_job(cmd, env)
                    rate, span = throughput(run_dir)
                    rows.append((kind, rate, span, wall))
                    print(f"{kind:>5} round {r}: {rate:6.1f} env steps/s, {rate:6.1f} frames "
                          f"scored/s over {span:5.1f} s of episodes; job {wall:5.1f} s "
                          "wall (start and stop included)", flush=True)  # fmt: skip
    finally:
        subprocess.run([RAY, "stop", "--force"], env=env, capture_output=True)
    local = [r[1] for r in rows if r[0] == "local"]
    on_ray = [r[1] for r in rows if r[0] == "ray"]
    ratio = (sum(on_ray) / len(on_ray)) / (sum(local) / len(local))
    walls = [r[3] for r in rows if r[0] == "ray"], [r[3] for r in rows if r[0] == "local"]
    print(f"Ray / local env steps/s: {ratio:.2f} (1 = no overhead); job wall time Ray / local: "
          f"{sum(walls[0]) / sum(walls[1]):.2f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
