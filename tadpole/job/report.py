"""The job's report: what will run (printed before it starts) and what it left (the final
lines: the evaluation rounds, the episode counts, the plot and the videos)."""

from __future__ import annotations

from pathlib import Path

from tadpole.common.plot import plot, read_evaluations, read_metrics
from tadpole.common.tasks import reports_success
from tadpole.job.plan import Plan, saved_config
from tadpole.models import prompt_note


def say(line: str) -> None:
    print(f"tadpole run: {line}", flush=True)


def opening(plan: Plan, run_dir: Path, seed_steps: int) -> None:
    """What will run: the task, its length, the scorer and why, the flags a resume changed."""
    cfg = saved_config(plan)
    total = int(cfg.steps or 0)
    what = plan.scorer + (f" ({plan.model})" if plan.model else "")
    say(f"{cfg.task} for {total} env steps; run folder {run_dir}")
    say(f"scorer {what}: {plan.why}")
    for name in plan.changed:
        flag = "--" + name.replace("_", "-")
        say(f"resume: {flag} {_shown(plan.config[name])} from the command line")
    if plan.prompt or plan.variant:
        reward = f"prompt {plan.prompt or 'the task default'!r}"
        if plan.variant:
            reward += f", {plan.variant} reward"
        if plan.negative_prompt:
            reward += f" against {plan.negative_prompt!r}"
        say(reward)
    if note := prompt_note(plan.model, plan.prompt, plan.negative_prompt):  # a misspelt word
        say(note)
    if plan.sky != "the task's own":
        say(f"sky: {plan.sky}")
    if plan.preset == "cpu-small":
        say("TD-MPC preset cpu-small (a small CPU preset, not the paper's)")
    if not plan.incarnation:  # a resume says it once the learner tells what the run holds
        seeding_note(total, seed_steps, updates=0)


def seeding_note(total: int, seed_steps: int, updates: int) -> None:
    """The note that `total` env steps train nothing, where that is true: they end within
    random seeding and the learner holds no update (a resumed run may hold some)."""
    if total <= seed_steps and updates == 0:
        say(f"note: {total} env steps end within random seeding ({seed_steps} steps of random "
            f"actions): nothing is trained; to learn, give --steps above {seed_steps} or "
            f"lower it with --set seed_steps=N")  # fmt: skip


def _shown(value: object) -> str:
    if isinstance(value, list):
        return " ".join(str(v) for v in value)
    if isinstance(value, bool):
        return "on" if value else "off"
    return str(value)


def closing(run_dir: Path, task: str) -> None:
    """The plot, and the final lines: the last evaluation round and the episode counts."""
    out = plot(run_dir)
    rows = read_metrics(run_dir)
    evals = [r for r in rows if r["kind"] == "eval"]
    videos = sorted((run_dir / "videos").glob("*.mp4")) if (run_dir / "videos").exists() else []
    rounds = read_evaluations(run_dir)
    if rounds:
        last = rounds[-1]
        rate = f"success rate {float(last['success_rate']):.2f}, " if reports_success(task) else ""
        say(f"{len(rounds)} evaluation round(s) in {run_dir / 'eval.csv'}; the last "
            f"({last['source']}, at {last['env_steps']} env steps): {rate}mean gt return "
            f"{float(last['gt_return']):.1f} over {last['episodes']} episode(s)")  # fmt: skip
    last_gt = float(evals[-1]["gt_return"]) if evals else float("nan")
    say(f"{len(rows) - len(evals)} training and {len(evals)} evaluation episodes; last eval "
        f"gt return {last_gt:.1f}; plot {out}; {len(videos)} videos in "
        f"{run_dir / 'videos'}")  # fmt: skip
