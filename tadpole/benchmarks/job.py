"""The default job (`tadpole run` with no arguments) by phase: env steps/s while seeding,
during the learner's catch-up burst and after it, and the reward server's CPU ms per frame
in each phase (from /proc/PID/stat of the server). Issue 18's target: catch-up at no less
than 0.8 of seeding.

Phases come from the learner's metrics.csv (one row per episode received: time, env steps,
updates): seeding until seed_steps env steps are in; catch-up while the learner is more than
one episode's updates behind one update per env step; after, the rest. Env steps are counted
when an episode reaches the learner, so rates are over whole episodes. The server's CPU time
is sampled every 0.5 s and read at each row's time. Frames scored = env steps x views.

    tadpole bench job [--threads auto] [--steps N] [--keep DIR] [-- extra `tadpole run` flags]

`--threads server=2,learner=1,actor=2` gives the budget the runner used before issue 18
(torch's default on a 2-core box for the server and actors); run both to compare.
"""

from __future__ import annotations

import argparse
import bisect
import csv
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def cpu_seconds(pid: int) -> float | None:
    """utime + stime of `pid` from /proc (None once it has gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / TICKS  # fields 14 and 15 of stat(5)


def sample_cpu(pid_file: Path, stop: threading.Event, out: list[tuple[float, float]]) -> None:
    """(wall time, CPU seconds) of the process in `pid_file`, every 0.5 s until `stop`."""
    pid = None
    while not stop.wait(0.5):
        if pid is None:
            if not pid_file.exists():
                continue
            pid = int(pid_file.read_text())
        cpu = cpu_seconds(pid)
        if cpu is not None:
            out.append((time.time(), cpu))


def cpu_at(samples: list[tuple[float, float]], t: float) -> float:
    """CPU seconds at wall time `t`, linearly between the two nearest samples."""
    times = [s[0] for s in samples]
    i = bisect.bisect_left(times, t)
    if i <= 0:
        return samples[0][1]
    if i >= len(samples):
        return samples[-1][1]
    (t0, c0), (t1, c1) = samples[i - 1], samples[i]
    return c0 + (c1 - c0) * (t - t0) / max(t1 - t0, 1e-9)


def phases(rows: list[dict[str, str]], seed_steps: int, per_step: float, episode: int):
    """Split the training rows into (name, first row, last row) phases."""
    rows = [r for r in rows if r["kind"] == "train"]
    out: dict[str, list[dict[str, str]]] = {"seeding": [], "catch-up": [], "after": []}
    caught_up = False
    for r in rows:
        steps, updates = float(r["env_steps"]), float(r["updates"])
        if steps <= seed_steps:
            out["seeding"].append(r)
        elif not caught_up and updates < (steps - episode) * per_step:
            out["catch-up"].append(r)
        else:
            caught_up = True
            out["after"].append(r)
    return out, rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="tadpole bench job",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--threads", default="auto", help="`tadpole run --threads` (default auto)")
    p.add_argument("--steps", type=int, default=None, help="env steps (unset: the job's)")
    p.add_argument("--keep", default=None, help="run folder to keep (default: a temporary one)")
    p.add_argument("extra", nargs="*", help="more `tadpole run` flags, after --")
    a = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(a.keep or Path(tmp) / "job")
        argv_run = [sys.executable, "-m", "tadpole", "run", "--run-dir", str(run_dir),
                    "--no-progress", "--threads", a.threads, *a.extra]  # fmt: skip
        if a.steps:
            argv_run += ["--steps", str(a.steps)]
        samples: list[tuple[float, float]] = []
        stop = threading.Event()
        sampler = threading.Thread(
            target=sample_cpu, args=(run_dir / "logs" / "reward-0.pid", stop, samples)
        )
        sampler.start()
        started = time.time()
        proc = subprocess.run(argv_run, capture_output=True, text=True)
        wall = time.time() - started
        stop.set()
        sampler.join()
        if proc.returncode != 0:  # still report the phases it got through
            print(proc.stdout[-2000:], proc.stderr[-2000:], sep="\n")
            print(f"(tadpole run exited with code {proc.returncode}; figures for what ran)")
        if not (run_dir / "metrics.csv").exists():
            return proc.returncode or 1
        learner = json.loads((run_dir / "learner.json").read_text())
        with open(run_dir / "metrics.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        threads_line = next(
            (line for line in proc.stdout.splitlines() if "threads" in line), "threads: ?"
        )
        views = 1
        plan = json.loads((run_dir / "run.json").read_text())
        if plan["config"].get("cameras"):
            views = len(plan["config"]["cameras"].split(","))
        seed_steps = int(learner["tdmpc"]["seed_steps"])
        per_step = float(learner["tdmpc"]["updates_per_step"])
        split, train = phases(rows, seed_steps, per_step, int(learner["episode_steps"]))
    print(f"the default job{' ' + ' '.join(a.extra) if a.extra else ''}: {wall:.1f} s wall, "
          f"{len(train)} training episodes; "
          f"{threads_line.removeprefix('tadpole run: ')}")  # fmt: skip
    rates: dict[str, float] = {}
    previous = None
    for name in ("seeding", "catch-up", "after"):
        sel = split[name]
        if not sel:
            print(f"  {name:9s}: no episodes in this phase")
            continue
        first = previous if previous is not None else sel[0]
        t0, t1 = float(first["time"]), float(sel[-1]["time"])
        s0, s1 = float(first["env_steps"]), float(sel[-1]["env_steps"])
        if name == "seeding" and previous is None:  # from the start of the job
            t0, s0 = started, 0.0
        rate = (s1 - s0) / max(t1 - t0, 1e-9)
        rates[name] = rate
        frames = (s1 - s0) * views
        cpu_ms = (
            (cpu_at(samples, t1) - cpu_at(samples, t0)) * 1e3 / frames
            if samples and frames
            else float("nan")
        )
        print(
            f"  {name:9s}: {rate:6.1f} env steps/s over {t1 - t0:6.1f} s ({s1 - s0:.0f} steps); "
            f"reward server {cpu_ms:6.1f} CPU ms per frame"
        )
        previous = sel[-1]
    if "seeding" in rates and "catch-up" in rates:
        ratio = rates["catch-up"] / rates["seeding"]
        verdict = "meets" if ratio >= 0.8 else "misses"
        print(f"  catch-up / seeding: {ratio:.2f} ({verdict} the 0.8 target)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
