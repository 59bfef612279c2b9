"""`eval-reward --model DIR`: does the reward mean what the prompt says? A semantic report.

    python -m tadpole.toy.evaluate --model tadpole/models/toy-cartpole [--frames 384] [--out DIR]

On held-out cartpole frames rendered fresh (a third upright, a third hanging, a third of any
pose), for the prompts "a pole pointing up" and "a pole hanging down" (each the other's
negative prompt), and for every reward variant:

- mean and spread of the reward per class (upright, hanging, other);
- AUC of aligned against misaligned frames (upright vs hanging for "up", the reverse for
  "down"): 1 is perfect, 0.5 chance, below 0.5 anti-aligned;
- Spearman correlation with the state predicate, cos(angle) for "up" and -cos(angle) for
  "down", over every frame.

Then a noise-level sweep (t = 100 ... 900) of aligned against misaligned rewards for "up"
(the paper's Fig. A1 analysis) as sweep.png, and a policy ranking: scripted policies
(`tadpole.toy.policies`) run on the task, every step's frame scored for "up", their mean
rewards ranked against their true order. Writes eval.json and sweep.png to --out and prints a
table. All variants come from one scorer pass per frame (uncond, prompt, negative branches),
through the shared math in `tadpole.server.reward`.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tadpole.config import parse
from tadpole.server.reward import VARIANTS, RewardVariant, variant_reward
from tadpole.server.scorer import ScoreJob, Scorer
from tadpole.toy.config import SWEEP_LEVELS, EvalRewardConfig

__all__ = ["EvalRewardConfig", "evaluate", "main", "run", "score_variants"]


def score_variants(
    scorer: Scorer,
    frames: np.ndarray,
    prompt: str,
    negative_prompt: str,
    *,
    noise_range: tuple[int, int],
    seed: int,
    batch: int = 64,
) -> dict[RewardVariant, np.ndarray]:
    """Every variant's reward (N,) for frames (N, H, W, 3), from one contrastive pass each.

    Frame i gets seed `seed + i`, so the variants see the same noise and a frame's reward does
    not depend on `batch`.
    """
    align, rec, rec_neg = [], [], []
    for start in range(0, len(frames), batch):
        part = frames[start : start + batch]
        seeds = np.arange(seed + start, seed + start + len(part), dtype=np.uint64)
        job = ScoreJob(
            part,
            prompt,
            seeds,
            noise_range=noise_range,
            variant="contrastive",
            negative_prompt=negative_prompt,
        )
        terms = scorer.score([job])[0]
        assert terms.rec_negative is not None
        align.append(terms.align)
        rec.append(terms.rec)
        rec_neg.append(terms.rec_negative)
    a, r, n = (torch.from_numpy(np.concatenate(x)) for x in (align, rec, rec_neg))
    return {v: variant_reward(v, a, r, n).numpy() for v in VARIANTS}


def _stats(values: np.ndarray) -> dict[str, float]:
    return {"mean": float(values.mean()), "std": float(values.std()), "n": int(len(values))}


def class_report(
    rewards: dict[RewardVariant, np.ndarray], angles: np.ndarray, aligned_up: bool
) -> dict[str, Any]:
    """Per variant: class stats, AUC aligned vs misaligned, Spearman vs the state predicate."""
    from tadpole.toy.captions import UPRIGHT_COS
    from tadpole.toy.metrics import auc, spearman

    cos = np.cos(angles)
    upright, hanging = cos > UPRIGHT_COS, cos < -UPRIGHT_COS
    other = ~(upright | hanging)
    aligned, misaligned = (upright, hanging) if aligned_up else (hanging, upright)
    predicate = cos if aligned_up else -cos
    out: dict[str, Any] = {}
    for v, r in rewards.items():
        out[v] = {
            "upright": _stats(r[upright]),
            "hanging": _stats(r[hanging]),
            "other": _stats(r[other]) if other.any() else None,
            "auc": auc(r[aligned], r[misaligned]),
            "spearman": spearman(r, predicate),
        }
    return out


def heldout_frames(config: EvalRewardConfig, renderer: Any) -> Any:
    """Fresh states from the eval seed: a third upright, a third hanging, a third any pose."""
    from tadpole.toy.data import Frames, render_poses, render_random

    band = math.radians(25.0)
    third = config.frames // 3
    poles = render_poses(third, config.seed, [(0.0, band), (math.pi - band, math.pi)], renderer)
    rest = render_random(config.frames - 2 * third, config.seed + 1, renderer=renderer)
    return Frames(
        np.concatenate([poles.frames, rest.frames]),
        np.concatenate([poles.positions, rest.positions]),
        np.concatenate([poles.angles, rest.angles]),
    )


def noise_sweep(scorer: Scorer, config: EvalRewardConfig, renderer: Any) -> dict[str, Any]:
    """Aligned (upright) vs misaligned (hanging) rewards for "up" at each noise level."""
    from tadpole.toy.captions import DOWN, UP
    from tadpole.toy.data import render_poses
    from tadpole.toy.metrics import auc

    band = math.radians(25.0)
    frames = render_poses(
        config.sweep_frames, config.seed + 2, [(0.0, band), (math.pi - band, math.pi)], renderer
    )
    n = config.sweep_frames
    levels: dict[str, Any] = {}
    for t in SWEEP_LEVELS:
        rewards = score_variants(
            scorer,
            frames.frames,
            UP,
            DOWN,
            noise_range=(t, t + 1),
            seed=config.seed + 3,
            batch=config.batch,
        )
        levels[str(t)] = {
            v: {
                "aligned": _stats(r[:n]),
                "misaligned": _stats(r[n:]),
                "auc": auc(r[:n], r[n:]),
            }
            for v, r in rewards.items()
        }
    return {"prompt": UP, "negative_prompt": DOWN, "frames_per_class": n, "levels": levels}


def run_policy(env: Any, name: str, steps: int, seed: int) -> tuple[np.ndarray, float]:
    """One episode of a scripted policy: its frames (T, H, W, 3) and its task return."""
    from tadpole.toy.policies import make_policy

    policy = make_policy(name, seed)
    obs, _ = env.reset(seed=seed)
    frames, ret = [], 0.0
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(np.array([policy(obs)], np.float32))
        frames.append(env.render())
        ret += float(reward)
        if terminated or truncated:
            break
    return np.stack(frames), ret


def policy_ranking(scorer: Scorer, config: EvalRewardConfig) -> dict[str, Any]:
    """Mean per-step reward of each scripted policy for "up", ranked against the task return."""
    from tadpole.actor.envs import make_env
    from tadpole.toy.captions import DOWN, UP
    from tadpole.toy.metrics import spearman
    from tadpole.toy.policies import POLICIES

    env = make_env(config.task, seed=config.seed, render_size=(64, 64), render_quality="fast")
    rows: dict[str, Any] = {}
    try:
        for i, name in enumerate(POLICIES):
            frames, ret = run_policy(env, name, config.policy_steps, config.seed + i)
            rewards = score_variants(
                scorer,
                frames,
                UP,
                DOWN,
                noise_range=config.noise_range,
                seed=config.seed + 1000 * (i + 1),
                batch=config.batch,
            )
            rows[name] = {"steps": len(frames), "task_return": ret}
            rows[name].update({v: float(r.mean()) for v, r in rewards.items()})
    finally:
        env.close()
    true_order = sorted(POLICIES, key=lambda p: rows[p]["task_return"])
    returns = np.array([rows[p]["task_return"] for p in POLICIES])
    ranking = {}
    for v in VARIANTS:
        means = np.array([rows[p][v] for p in POLICIES])
        order = [POLICIES[i] for i in np.argsort(means, kind="stable")]
        ranking[v] = {
            "order": order,
            "spearman_vs_return": spearman(means, returns),
            "matches_true_order": order == true_order,
        }
    return {"prompt": UP, "policies": rows, "true_order": true_order, "ranking": ranking}


def plot_sweep(sweep: dict[str, Any], path: Path) -> None:
    """sweep.png: per variant, mean +- std of aligned and misaligned rewards against t."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = [int(t) for t in sweep["levels"]]
    fig, axes = plt.subplots(1, len(VARIANTS), figsize=(4.2 * len(VARIANTS), 3.6))
    for ax, v in zip(axes, VARIANTS, strict=True):
        for group, color in (("aligned", "tab:green"), ("misaligned", "tab:red")):
            mean = np.array([sweep["levels"][str(t)][v][group]["mean"] for t in levels])
            std = np.array([sweep["levels"][str(t)][v][group]["std"] for t in levels])
            label = "upright (aligned)" if group == "aligned" else "hanging (misaligned)"
            ax.plot(levels, mean, marker="o", color=color, label=label)
            ax.fill_between(levels, mean - std, mean + std, color=color, alpha=0.2)
        aucs = [sweep["levels"][str(t)][v]["auc"] for t in levels]
        ax.set_title(f"{v}  (AUC {min(aucs):.2f}..{max(aucs):.2f})")
        ax.set_xlabel("noise level t")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(f'reward for "{sweep["prompt"]}"')
    axes[0].legend(fontsize=8)
    fig.suptitle("toy cartpole model: reward vs noise level")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def format_table(report: dict[str, Any]) -> str:
    """The report as a plain-text table."""
    lines = [
        f"{'prompt':<22} {'variant':<12} {'upright':>15} {'hanging':>15} {'AUC':>6} {'rho':>6}"
    ]
    for prompt, per_variant in report["classes"].items():
        for v, s in per_variant.items():
            up, down = s["upright"], s["hanging"]
            lines.append(
                f"{prompt:<22} {v:<12} {up['mean']:>7.3f} ±{up['std']:<6.3f} "
                f"{down['mean']:>7.3f} ±{down['std']:<6.3f} {s['auc']:>6.3f} {s['spearman']:>6.3f}"
            )
    sweep = report.get("sweep")
    if sweep:
        lines.append("")
        lines.append(f'AUC by noise level for "{sweep["prompt"]}":')
        lines.append(f"{'t':>5} " + " ".join(f"{v:>12}" for v in VARIANTS))
        for t, row in sweep["levels"].items():
            lines.append(f"{t:>5} " + " ".join(f"{row[v]['auc']:>12.3f}" for v in VARIANTS))
    ranking = report.get("policies")
    if ranking:
        lines.append("")
        lines.append(f'policies, mean reward per step for "{ranking["prompt"]}":')
        lines.append(f"{'policy':<10} {'return':>8} " + " ".join(f"{v:>12}" for v in VARIANTS))
        for name, row in ranking["policies"].items():
            lines.append(
                f"{name:<10} {row['task_return']:>8.1f} "
                + " ".join(f"{row[v]:>12.3f}" for v in VARIANTS)
            )
        for v, r in ranking["ranking"].items():
            verdict = "true order" if r["matches_true_order"] else "not the true order"
            lines.append(
                f"  {v:<12} rho vs return {r['spearman_vs_return']:>6.3f}: "
                f"{' < '.join(r['order'])} ({verdict})"
            )
    return "\n".join(lines)


def evaluate(config: EvalRewardConfig) -> dict[str, Any]:
    """Run every part of the report; write eval.json and sweep.png; return the report."""
    from tadpole.server.diffusion import DiffusionScorer
    from tadpole.toy.captions import DOWN, UP
    from tadpole.toy.data import StateRenderer

    if config.threads > 0:
        torch.set_num_threads(config.threads)
    started = time.perf_counter()
    scorer = DiffusionScorer(config.model, device=config.device, dtype=config.dtype)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {"config": asdict(config), "classes": {}}
    with StateRenderer(config.task, seed=config.seed) as renderer:
        data = heldout_frames(config, renderer)
        scored = time.perf_counter()
        for prompt, negative, aligned_up in ((UP, DOWN, True), (DOWN, UP, False)):
            rewards = score_variants(
                scorer,
                data.frames,
                prompt,
                negative,
                noise_range=config.noise_range,
                seed=config.seed,
                batch=config.batch,
            )
            report["classes"][prompt] = class_report(rewards, data.angles, aligned_up)
        report["frames_per_second"] = round(2 * len(data) / (time.perf_counter() - scored), 1)
        report["sweep"] = noise_sweep(scorer, config, renderer)
    plot_sweep(report["sweep"], out / "sweep.png")
    if config.policy_steps > 0:
        report["policies"] = policy_ranking(scorer, config)
    report["seconds"] = round(time.perf_counter() - started, 1)
    (out / "eval.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def run(config: EvalRewardConfig) -> int:
    """Evaluate with `config`; print the table; 2 on bad input."""
    from tadpole.server.models import ModelNotFoundError, offline

    offline()
    try:
        report = evaluate(config)
    except (ValueError, ModelNotFoundError) as e:
        print(f"eval-reward: {e}", file=sys.stderr)
        return 2
    print(format_table(report))
    print(
        f"\neval-reward: {report['seconds']} s; scoring {report['frames_per_second']} frames/s "
        f"(3 UNet branches each); wrote {Path(config.out) / 'eval.json'} and "
        f"{Path(config.out) / 'sweep.png'}"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point: `python -m tadpole.toy.evaluate [--model DIR] [flags]`."""
    argv = sys.argv[1:] if argv is None else argv
    return run(parse(EvalRewardConfig, argv, prog="tadpole eval-reward"))


if __name__ == "__main__":
    sys.exit(main())
