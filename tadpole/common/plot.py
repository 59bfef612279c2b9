"""A run folder's metrics and its plot (RUN_DIR/plot.png), for `tadpole run` and the learner.

The learner writes metrics.csv (one row per episode) and eval.csv (one row per evaluation
round); both `tadpole run`'s report and a bounded `tadpole learn` draw the plot from them.
Every evaluation round sits at one x in every panel: the env steps at which it was opened
(its eval.csv row), where its episodes are counted, whenever they arrived.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

from tadpole.common.tasks import reports_success


def read_metrics(run_dir: Path) -> list[dict[str, str]]:
    """metrics.csv's rows: one per episode received (train and eval)."""
    return _read(run_dir / "metrics.csv")


def read_evaluations(run_dir: Path) -> list[dict[str, str]]:
    """The learner's evaluation rounds (eval.csv): success rate over `episodes` each."""
    return _read(run_dir / "eval.csv")


def _read(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def eval_panel(task: str) -> tuple[str, str]:
    """The eval.csv column the plot shows per evaluation round, and the panel's title: the
    success rate where the task reports success (Meta-World), else the mean ground-truth
    return (dm_control tasks have no success signal: a rate would read 0 however well)."""
    if reports_success(task):
        return "success_rate", "evaluation success rate (n = episodes)"
    return "gt_return", "evaluation gt return, round mean (n = episodes)"


def eval_points(
    rows: list[dict[str, str]], rounds: list[dict[str, str]], key: str
) -> tuple[list[int], list[float]]:
    """Evaluation markers for a per-episode panel: each round's mean at the round's x; from
    metrics.csv's eval episodes only where there is no eval.csv (a run from before it)."""
    if rounds:
        return [int(float(r["env_steps"])) for r in rounds], [float(r[key]) for r in rounds]
    sel = [r for r in rows if r["kind"] == "eval"]
    return [int(float(r["env_steps"])) for r in sel], [float(r[key]) for r in sel]


def trend_segments(
    xs: list[int], ys: list[float], episodes: list[int]
) -> list[tuple[tuple[int, int], tuple[float, float]]]:
    """The lines between consecutive rounds, only where both rounds have 2+ episodes: a line
    between single-episode points would draw a trend that one episode cannot show."""
    return [
        ((xs[i], xs[i + 1]), (ys[i], ys[i + 1]))
        for i in range(len(xs) - 1)
        if episodes[i] > 1 and episodes[i + 1] > 1
    ]


def plot(run_dir: Path) -> Path | None:
    """Text reward and ground-truth return per episode over env steps, as RUN_DIR/plot.png."""
    rows = read_metrics(run_dir)
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seed_steps, heading, task = 0, "", ""
    if (run_dir / "learner.json").exists():
        doc = json.loads((run_dir / "learner.json").read_text())
        seed_steps = int(doc["tdmpc"]["seed_steps"])
        task = doc["learn"]["task"]
        heading = f"{task}: {doc['prompt']!r}"
    if (run_dir / "run.json").exists():
        plan = json.loads((run_dir / "run.json").read_text())
        heading += f" | {plan['scorer']} scorer"
        if plan.get("variant"):
            heading += f", {plan['variant']} reward"
        if plan.get("negative_prompt"):
            heading += f" vs {plan['negative_prompt']!r}"
    rounds = read_evaluations(run_dir)
    fig, axes = plt.subplots(1, 3 if rounds else 2, figsize=(15 if rounds else 10, 3.8),
                             constrained_layout=True)  # fmt: skip
    for ax, key, title in (
        (axes[0], "text_return", "text reward per episode"),
        (axes[1], "gt_return", "ground-truth return per episode"),
    ):
        train = [r for r in rows if r["kind"] == "train"]
        if train:
            ax.plot([int(float(r["env_steps"])) for r in train], [float(r[key]) for r in train],
                    "o", ms=3, label="train")  # fmt: skip
        xs, ys = eval_points(rows, rounds, key)
        if xs:
            ax.plot(xs, ys, "s", ms=6, label="eval (round mean)" if rounds else "eval")
        if seed_steps:
            ax.axvline(seed_steps, color="grey", ls="--", lw=1, label="end of random seeding")
        ax.set_title(title)
        ax.set_xlabel("env steps received by the learner")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if rounds:  # each evaluation round's success rate (or mean return), with its episode count
        ax = axes[2]
        column, title = eval_panel(task)
        xs, ys = eval_points(rows, rounds, column)
        episodes = [int(r["episodes"]) for r in rounds]
        ax.plot(xs, ys, "D", ms=5, color="C0")
        for (x0, x1), (y0, y1) in trend_segments(xs, ys, episodes):
            ax.plot([x0, x1], [y0, y1], "-", color="C0")
        for x, y, n in zip(xs, ys, episodes, strict=True):
            ax.annotate(f"n={n}", (x, y), textcoords="offset points", xytext=(0, 6),
                        ha="center", fontsize=7)  # fmt: skip
        if column == "success_rate":
            ax.set_ylim(-0.05, 1.1)
        ax.set_title(title)
        ax.set_xlabel("env steps received by the learner")
        ax.grid(alpha=0.3)
    if heading:
        fig.suptitle(heading, fontsize=10)
    out = run_dir / "plot.png"
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
