"""Learning check: TD-MPC on a plain dm_control task with its ground-truth reward, in one
process, on the CPU. A script, not a CI test: it shows the return climbing well above random.

The official loop: collect a whole episode (uniform random actions for the seed steps, then
MPPI with exploration noise, warm-started step to step, planned at the episode's first step
count), add it to the replay, then run the gradient updates it is owed (one per agent step
received; at the end of the seed phase all of them at once). Every `--eval-every` episodes an
evaluation episode plans deterministically. The seed episodes are the random-policy baseline.

Writes PREFIX.csv (one row per episode, flushed as it goes) and PREFIX.png (the curve).

    python scripts/learning_check.py [--task cartpole-swingup] [--action-repeat 8]
        [--preset cpu-small] [--minutes 30] [--max-steps N] [--seed 0]
        [--out docs/learning-check-cartpole]
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tadpole.actor.envs import make_env
from tadpole.learner.config import PRESETS
from tadpole.learner.replay import ReplayBuffer
from tadpole.learner.tdmpc import TDMPC

FIELDS = [
    "episode",
    "kind",
    "agent_steps",
    "env_steps",
    "return",
    "updates",
    "wall_s",
    "consistency_loss",
    "reward_loss",
    "value_loss",
    "pi_loss",
]


def run_episode(
    env: Any, agent: TDMPC, step: int, seed: int, kind: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One episode: "seed" (random), "train" (plans and explores) or "eval" (plan means).

    Returns obs (T+1, O), action (T, A), ground-truth reward (T,)."""
    obs, _ = env.reset(seed=seed)
    observations, actions, rewards = [obs], [], []
    mean: torch.Tensor | None = None
    done = False
    while not done:
        if kind == "seed":
            action = agent.random_actions(1)
        else:
            action, mean = agent.plan(
                torch.from_numpy(obs)[None],
                step=step,
                eval_mode=kind == "eval",
                prev_mean=mean,
                has_prev=None if mean is None else torch.ones(1, dtype=torch.bool),
            )
        a = action[0].cpu().numpy().astype(np.float32)
        obs, _, terminated, truncated, info = env.step(a)
        observations.append(obs)
        actions.append(a)
        rewards.append(float(info["gt_reward"]))
        done = terminated or truncated
    return np.stack(observations), np.stack(actions), np.asarray(rewards, np.float32)


def plot(rows: list[dict[str, Any]], path: Path, title: str) -> None:
    """Training and evaluation returns against environment steps, random return marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def series(kind: str) -> tuple[list[float], list[float]]:
        picked = [r for r in rows if r["kind"] == kind]
        return [r["env_steps"] for r in picked], [r["return"] for r in picked]

    fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    xs, ys = series("seed")
    if ys:
        ax.axhline(float(np.mean(ys)), color="grey", ls="--", label=f"random ({np.mean(ys):.0f})")
        ax.plot(xs, ys, "o", color="grey", ms=3)
    xs, ys = series("train")
    ax.plot(xs, ys, ".", color="tab:blue", alpha=0.6, label="training episodes (exploring)")
    xs, ys = series("eval")
    if ys:
        ax.plot(xs, ys, "-o", color="tab:orange", ms=3, label="evaluation (plan mean)")
    ax.set_xlabel("environment steps (simulator control steps)")
    ax.set_ylabel("episode return (ground truth)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.set_ylim(bottom=0)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def summarise(rows: list[dict[str, Any]]) -> None:
    """Print the random baseline and the evaluation returns."""
    random_returns = [r["return"] for r in rows if r["kind"] == "seed"]
    evals = [r["return"] for r in rows if r["kind"] == "eval"]
    train = [r["return"] for r in rows if r["kind"] == "train"]
    print(f"random policy (seed episodes): mean return {np.mean(random_returns):.1f}")
    if train:
        print(f"training episodes: last 10 mean {np.mean(train[-10:]):.1f} ({len(train)} in all)")
    if evals:
        print(f"evaluation: last {evals[-1]:.1f}, best {max(evals):.1f} ({len(evals)} episodes)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--task", default="cartpole-swingup")
    p.add_argument("--action-repeat", type=int, default=8, help="official cartpole: 8")
    p.add_argument("--preset", default="cpu-small", choices=list(PRESETS))
    p.add_argument("--minutes", type=float, default=30.0, help="stop after this wall time")
    p.add_argument("--max-steps", type=int, default=None, help="stop after these agent steps")
    p.add_argument("--eval-every", type=int, default=5, help="an eval episode every N")
    p.add_argument("--seed-steps", type=int, default=None, help="override the preset's")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--out", default="docs/learning-check-cartpole", help="CSV/PNG prefix")
    p.add_argument("--plot-only", action="store_true", help="re-plot PREFIX.csv; no training")
    a = p.parse_args(argv)
    out = Path(a.out)
    title = (
        f"TD-MPC ({a.preset} preset, not the paper's) on {a.task}\n"
        f"action repeat {a.action_repeat}, seed {a.seed}, 2-core shared CPU"
    )
    if a.plot_only:
        with open(out.with_suffix(".csv"), newline="") as f:
            logged: list[dict[str, Any]] = [
                {**r, "env_steps": int(r["env_steps"]), "return": float(r["return"])}
                for r in csv.DictReader(f)
            ]
        summarise(logged)
        plot(logged, out.with_suffix(".png"), title)
        return 0

    torch.set_num_threads(a.threads)
    cfg = PRESETS[a.preset]
    if a.seed_steps is not None:
        cfg = dataclasses.replace(cfg, seed_steps=a.seed_steps)
    env = make_env(a.task, seed=a.seed, action_repeat=a.action_repeat, render_quality="fast")
    obs_dim, action_dim = env.observation_space.shape[0], env.action_space.shape[0]
    agent = TDMPC(cfg, obs_dim, action_dim, seed=a.seed)
    replay = ReplayBuffer(
        cfg, obs_dim, action_dim, episode_length=env.max_episode_steps, seed=a.seed
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    rows: list[dict[str, Any]] = []
    steps = updates = episode = 0
    losses: dict[str, float] = {}
    with open(out.with_suffix(".csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, FIELDS)
        writer.writeheader()

        def log(kind: str, ret: float) -> None:
            row = {
                "episode": episode,
                "kind": kind,
                "agent_steps": steps,
                "env_steps": steps * a.action_repeat,
                "return": round(ret, 3),
                "updates": updates,
                "wall_s": round(time.monotonic() - started, 1),
                **{k: round(losses.get(k, float("nan")), 5) for k in FIELDS[7:]},
            }
            rows.append(row)
            writer.writerow(row)
            f.flush()
            print(
                f"{row['wall_s']:7.1f}s ep {episode:4d} {kind:5s} steps {steps:6d} "
                f"return {ret:7.1f} updates {updates}",
                flush=True,
            )

        while time.monotonic() - started < a.minutes * 60:
            if a.max_steps is not None and steps >= a.max_steps:
                break
            kind = "seed" if agent.seeding(steps) else "train"
            o, act, rew = run_episode(env, agent, steps, a.seed * 100_000 + episode, kind)
            replay.add_episode(o, act, rew)
            steps += len(act)
            episode += 1
            if not agent.seeding(steps):
                due = int(steps * cfg.updates_per_step) - updates
                for _ in range(due):
                    losses = agent.update(replay, step=steps)
                    updates += 1
            log(kind, float(rew.sum()))
            if kind == "train" and episode % a.eval_every == 0:
                _, _, rew = run_episode(env, agent, steps, 10**9 + episode, "eval")
                log("eval", float(rew.sum()))
    env.close()

    summarise(rows)
    try:
        plot(rows, out.with_suffix(".png"), title)
    except ImportError:
        print("matplotlib is not installed: no PNG (pip install matplotlib)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
