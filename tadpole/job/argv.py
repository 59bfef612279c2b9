"""Each child's command line, from the plan: the same for every backend.

A backend gives the addresses (loopback ports, or placeholders that a Ray Process resolves on
its node) and the port files; everything else comes from the plan, so a restart, an
evaluation actor and a Ray actor run what a local run runs.
"""

from __future__ import annotations

import sys
from pathlib import Path

from tadpole.common.threads import ThreadBudget, budget_for, parse_budget
from tadpole.job.checks import server_normalization
from tadpole.job.plan import (
    Plan,
    actor_episode_steps,
    default_action_repeat,
    saved_config,
)


def _py(*args: str) -> list[str]:
    return [sys.executable, *args]


class JobArgv:
    """The argv of the reward servers, the learner and the actors of one run."""

    def __init__(self, plan: Plan, run_dir: Path):
        self.plan = plan
        self.cfg = cfg = saved_config(plan)
        self.run_dir = run_dir
        auto = budget_for(cfg.reward_replicas, cfg.actors * cfg.envs_per_actor)
        self.threads: ThreadBudget = (
            auto if cfg.threads == "auto" else parse_budget(cfg.threads, auto)
        )
        """CPU threads per process by role (`tadpole.common.threads`)."""

    def server(self, i: int, port: int, port_file: str) -> list[str]:
        p, c = self.plan, self.cfg
        image = "mock" if c.video else p.scorer  # --video: the image model is unused
        argv = _py("-m", "tadpole", "serve", "--port", str(port), "--port-file", port_file,
                   "--scorer", image, "--device", p.device)  # fmt: skip
        if c.video:
            argv += ["--video-scorer", p.scorer]
            if p.model:
                argv += ["--video-model", p.model]
        elif p.model:
            argv += ["--clip-model" if p.scorer == "clip" else "--model", p.model]
        if p.variant:
            argv += ["--variant", p.variant]
        if p.negative_prompt:
            argv += ["--negative-prompt", p.negative_prompt]
        normalization = server_normalization(c, p.scorer)
        if normalization:
            argv += ["--normalization", normalization]
        if c.clip_baseline is not None:
            argv += ["--clip-baseline", c.clip_baseline]
        if c.clip_alpha is not None:
            argv += ["--clip-alpha", repr(c.clip_alpha)]
        return argv

    def learner(self, port: int, port_file: str) -> list[str]:
        c, p = self.cfg, self.plan
        argv = _py("-m", "tadpole.learner.process", "--task", c.task, "--run-dir",
                   str(self.run_dir), "--port", str(port), "--port-file", port_file,
                   "--device", p.device, "--seed", str(c.seed), "--checkpoint-every",
                   str(c.checkpoint_every), "--threads", str(self.threads.learner))  # fmt: skip
        if p.preset:
            argv += ["--preset", p.preset]
        episode = actor_episode_steps(c)
        if episode:
            argv += ["--episode-steps", str(episode)]
        # The run's length is the learner's train_steps too: one number, no updates past it.
        argv += ["--set", *c.set, f"train_steps={c.steps}"]
        if p.prompt:
            argv += ["--prompt", p.prompt]
        if c.reward_norm != "none":
            argv += ["--reward-norm", c.reward_norm]
        return argv

    def actor_id(self, i: int) -> str:
        """`actor-I`, with the incarnation after a resume (ids stay unique across runs)."""
        return f"actor-{i}" + (f".r{self.plan.incarnation}" if self.plan.incarnation else "")

    def eval_id(self) -> str:
        return f"eval.r{self.plan.incarnation}"

    def actor(self, i: int, reward: str, learner: str, actor_id: str | None = None) -> list[str]:
        c, p = self.cfg, self.plan
        argv = _py("-m", "tadpole.actor.process", "--env", c.task, "--reward-server", reward,
                   "--learner", learner, "--num-envs", str(c.envs_per_actor),
                   "--seed", str(c.seed * 1000 + 17 * i + 100_000 * p.incarnation),
                   "--actor-id", actor_id or self.actor_id(i), "--render-quality",
                   p.render_quality,
                   "--eval-dir", str(self.run_dir / "videos"), "--max-backlog",
                   str(max(8, c.envs_per_actor)), "--log-every-s", "0")  # fmt: skip
        if p.render_size:
            argv += ["--render-size", str(p.render_size)]
        if c.episode_steps:
            argv += ["--max-steps", str(c.episode_steps)]
        if c.cameras:
            argv += ["--cameras", c.cameras]
        if c.video:
            argv += ["--video"]
            if c.video_window:
                argv += ["--video-window", str(c.video_window)]
        if c.noise_level != "episode":
            argv += ["--noise-level", c.noise_level]
        if c.explain_videos:
            argv += ["--explain-videos"]
        if c.sky:
            argv += ["--sky", str(Path(c.sky).resolve())]
        if c.noise_range:
            argv += ["--noise-range", *(str(int(v)) for v in c.noise_range)]
        repeat = c.action_repeat or default_action_repeat(c.task)
        if repeat:
            argv += ["--action-repeat", str(repeat)]
        if p.prompt:
            argv += ["--prompt", p.prompt]
        return argv

    def evaluation(self, reward: str, learner: str, actor_id: str) -> list[str]:
        """The final evaluation: `plan.eval_episodes` episodes (the TD-MPC config's, for
        every backend) by one eval-only actor, noise-free, with videos; its seed is the one
        after the training actors'."""
        argv = self.actor(self.cfg.actors, reward, learner, actor_id)
        return [*argv, "--eval-only", "--episodes", str(self.plan.eval_episodes)]
