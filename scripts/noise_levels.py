"""Reward variance with one noise level t per episode (the authors' draw) or one per frame.

Rolls out random-action episodes of cartpole-swingup (64x64, fast rendering), scores every
frame with the shipped toy cartpole model against its prompt, once with t drawn per frame (from
the frame's seed) and once with one t per episode (a timestep seed per episode). The frames and
the frames' seeds are the same both ways, so the source noise eps is identical and only the
draw of t differs. Then it scores one fixed frame as if it were every step of an episode: there
the spread is the reward noise alone.

Writes PREFIX.csv (one row per noise-level option and statistic) and prints a table.

    python scripts/noise_levels.py [--episodes 6] [--steps 40] [--out docs/noise-levels]
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np
import torch

from tadpole.actor.envs import make_env
from tadpole.common.scoring import InProcessScorer
from tadpole.job.plan import TOY_MODEL
from tadpole.server.diffusion import DiffusionScorer

PROMPT = "a pole pointing up"


def rollouts(episodes: int, steps: int, seed: int) -> np.ndarray:
    """(E, T, 64, 64, 3) frames of random-action cartpole-swingup episodes."""
    env = make_env("cartpole-swingup", seed=seed, render_size=64, render_quality="fast")
    rng = np.random.default_rng(seed)
    out = np.zeros((episodes, steps, 64, 64, 3), np.uint8)
    try:
        for e in range(episodes):
            env.reset(seed=seed + e)
            for t in range(steps):
                env.step(rng.uniform(-1, 1, env.action_space.shape))
                out[e, t] = env.render()
    finally:
        env.close()
    return out


def score(scorer: InProcessScorer, frames: np.ndarray, per_episode: bool) -> np.ndarray:
    """(E, T) rewards; the frames' seeds depend on (episode, step) only."""
    e_count, steps = frames.shape[:2]
    rewards = np.zeros((e_count, steps))
    for e in range(e_count):
        seeds = [1_000_003 * e + t for t in range(steps)]
        timestep_seeds = [77_777 + e] * steps if per_episode else None  # None: t per frame
        rewards[e] = scorer.score(frames[e], PROMPT, seeds, timestep_seeds=timestep_seeds).rewards
    return rewards


def stats(rewards: np.ndarray) -> dict[str, float]:
    """Within-episode std, std of step-to-step differences, std of episode means."""
    return {
        "within_episode_std": float(rewards.std(axis=1, ddof=1).mean()),
        "step_difference_std": float(np.diff(rewards, axis=1).std(axis=1, ddof=1).mean()),
        "episode_mean_std": float(rewards.mean(axis=1).std(ddof=1)),
        "mean_reward": float(rewards.mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("docs/noise-levels"))
    args = parser.parse_args()

    torch.set_num_threads(1)  # the fastest on a small shared CPU (no oversubscription)
    start = time.perf_counter()
    scorer = InProcessScorer(DiffusionScorer(str(TOY_MODEL), device="cpu"))
    frames = rollouts(args.episodes, args.steps, args.seed)
    # One fixed frame (the first frame of episode 0) repeated as every step of every episode.
    still = np.broadcast_to(frames[0, :1], frames.shape)
    rows = []
    for name, data in (("episodes", frames), ("one fixed frame", still)):
        for option, per_episode in (("per frame", False), ("per episode", True)):
            rows.append(
                {"frames": name, "t drawn": option, **stats(score(scorer, data, per_episode))}
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out.with_suffix(".csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"{args.episodes} episodes x {args.steps} steps, toy cartpole model, prompt {PROMPT!r}")
    print(f"{'frames':16} {'t drawn':12} {'within-ep std':>14} {'step-diff std':>14} "
          f"{'ep-mean std':>12} {'mean':>8}")  # fmt: skip
    for r in rows:
        print(f"{r['frames']:16} {r['t drawn']:12} {r['within_episode_std']:14.4f} "
              f"{r['step_difference_std']:14.4f} {r['episode_mean_std']:12.4f} "
              f"{r['mean_reward']:8.4f}")  # fmt: skip
    print(f"wrote {args.out.with_suffix('.csv')} in {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
