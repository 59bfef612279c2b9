"""Render and simulation throughput of the TADPoLe environments on this machine's GL backend.

Prints, per task, frames/s of ``env.render()`` at the task's reward size and at 64², in "fast"
and "paper" quality, and control steps/s of ``env.step()`` with no rendering. Medians over
``--frames`` renders (each after a step, which is not timed). Not a test: figures depend on the
machine. Run: ``python -m tadpole.benchmarks.render [--frames N] [--tasks ...]``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Sequence

import numpy as np

from tadpole.actor import rendering

DEFAULT_TASKS = ("humanoid-stand", "dog-stand", "mw-door-open")
SMALL_SIZE = 64


def _render_fps(name: str, size: int | None, quality: str, frames: int) -> tuple[int, float]:
    """Returns (frame side, median frames/s) of rendering ``name`` at ``size`` in ``quality``."""
    from tadpole.actor.envs import make_env

    env = make_env(name, render_size=size, render_quality=quality)  # type: ignore[arg-type]
    try:
        env.reset()
        env.render()  # warm-up: GL context, texture upload
        rng = np.random.default_rng(0)
        times = []
        for _ in range(frames):
            _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
            if terminated or truncated:
                env.reset()
            start = time.perf_counter()
            env.render()
            times.append(time.perf_counter() - start)
        return env.task_spec.render_size[0], 1.0 / statistics.median(times)
    finally:
        env.close()


def _step_rate(name: str, agent_steps: int) -> tuple[float, float]:
    """Returns (agent steps/s, simulator control steps/s) of ``name`` without rendering."""
    from tadpole.actor.envs import make_env

    env = make_env(name, render_size=SMALL_SIZE, render_quality="fast")
    try:
        rng = np.random.default_rng(0)
        shape = env.action_space.shape or ()
        actions = rng.uniform(-1, 1, (agent_steps, *shape))
        env.reset()
        sim_steps = 0
        start = time.perf_counter()
        for action in actions:
            before = env.sim_steps
            _, _, terminated, truncated, _ = env.step(action)
            sim_steps += env.sim_steps - before
            if terminated or truncated:
                env.reset()  # timed too: resets are part of acting
        elapsed = time.perf_counter() - start
        return agent_steps / elapsed, sim_steps / elapsed
    finally:
        env.close()


def main(argv: Sequence[str] | None = None) -> int:
    """Prints render frames/s and step rates for each task; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40, help="renders timed per setting")
    parser.add_argument("--steps", type=int, default=600, help="agent steps timed per task")
    parser.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS), help="task names")
    args = parser.parse_args(argv)

    backend = rendering.ensure_gl_backend()
    print(f"MUJOCO_GL={backend}; medians over {args.frames} frames")
    print(f"{'task':<18} {'size':>6} {'fast fps':>9} {'paper fps':>10}")
    for name in args.tasks:
        for size in (None, SMALL_SIZE):
            side, fast = _render_fps(name, size, "fast", args.frames)
            _, paper = _render_fps(name, size, "paper", args.frames)
            print(f"{name:<18} {f'{side}²':>6} {fast:>9.1f} {paper:>10.1f}", flush=True)
    print(f"\n{'task':<18} {'agent steps/s':>14} {'sim steps/s':>12}  (no rendering)")
    for name in args.tasks:
        agent_rate, sim_rate = _step_rate(name, args.steps)
        print(f"{name:<18} {agent_rate:>14.0f} {sim_rate:>12.0f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
