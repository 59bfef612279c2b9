"""`tadpole run`: the whole system as local processes on loopback, from one config.

It starts `reward_replicas` reward servers, the learner and `actors` actor processes, shows
live progress, and leaves a run folder:

    RUN_DIR/run.json          the resolved config (what `--resume` reads back)
    RUN_DIR/metrics.csv       one row per episode (train and eval), written by the learner
    RUN_DIR/tensorboard/      TensorBoard events
    RUN_DIR/eval.csv          one row per evaluation round: success rate over its episodes
    RUN_DIR/checkpoint/       the learner's latest checkpoint (a link to checkpoint-N/);
                              episodes.log its episode log
    RUN_DIR/videos/           evaluation videos (mp4)
    RUN_DIR/plot.png          text reward and ground-truth return over env steps
    RUN_DIR/logs/*.log        each process's output

Ctrl-C (or SIGTERM) stops the actors first (each drops or finishes its in-flight episode and
flushes what the learner has not acknowledged), then the learner (final checkpoint), then the
reward servers. Children also get SIGTERM if this process dies (PR_SET_PDEATHSIG, set by
`tadpole.common.lifeline` after exec: no Python runs between fork and exec), so nothing is
orphaned. Each process gets a CPU thread budget (`--threads`, `tadpole.common.threads`).
`tadpole run --resume RUN_DIR` continues a run where it stopped.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from tadpole.common import lifeline
from tadpole.common.tasks import reports_success
from tadpole.common.threads import ThreadBudget, budget_for, env_for, parse_budget
from tadpole.config import ArgumentParser, add_arguments, from_args

TOY_MODEL = Path(__file__).resolve().parent / "models" / "toy-cartpole"
"""The toy text-to-image model the project trains and ships (see `tadpole train-toy-model`)."""
SD_IMAGE_MODEL = "stabilityai/stable-diffusion-2-1-base"
TOY_PROMPT, TOY_NEGATIVE_PROMPT = "a pole pointing up", "a pole hanging down"
"""The toy model's default task in words, scored contrastively (rec(prompt) - rec(negative))."""
MAX_RESTARTS = 3
"""Unexpected exits of one process that the run survives by restarting it."""


@dataclass(frozen=True)
class RunConfig:
    """`tadpole run`: reward server(s), a learner and actors as local processes."""

    task: str = field(default="cartpole-swingup", metadata={"help": "task to learn"})
    prompt: str | None = field(
        default=None, metadata={"help": "text prompt (unset: the scorer's or task's default)"}
    )
    steps: int | None = field(
        default=None,
        metadata={
            "help": "environment (agent) steps to train for (unset: the TD-MPC preset's "
            "train_steps; cpu-small: 2000)"
        },
    )
    scorer: Literal["auto", "mock", "diffusion"] = field(
        default="auto",
        metadata={
            "help": "auto: real weights when present, else the shipped toy model for "
            "cartpole, else the mock scorer (it says which and why)"
        },
    )
    model: str | None = field(
        default=None, metadata={"help": "diffusers folder or Hub id for the diffusion scorer"}
    )
    variant: str | None = field(
        default=None,
        metadata={"help": "reward variant (paper, rec, contrastive; unset: the scorer's default)"},
    )
    negative_prompt: str | None = field(
        default=None, metadata={"help": "negative prompt for the contrastive variant"}
    )
    actors: int = field(default=2, metadata={"help": "actor processes"})
    envs_per_actor: int = field(default=1, metadata={"help": "envs stepped in lockstep per actor"})
    reward_replicas: int = field(
        default=1, metadata={"help": "reward servers, balanced round-robin by the actors"}
    )
    preset: str | None = field(
        default=None,
        metadata={"help": "TD-MPC preset (unset: cpu-small without a GPU, else by task)"},
    )
    set: list[str] = field(
        default_factory=list, metadata={"help": "TD-MPC overrides KEY=VALUE (see tadpole learn)"}
    )
    episode_steps: int | None = field(
        default=None, metadata={"help": "cut episodes to this many agent steps (unset: the task's)"}
    )
    action_repeat: int | None = field(
        default=None, metadata={"help": "simulator steps per agent step (unset: the task's)"}
    )
    cameras: str | None = field(
        default=None,
        metadata={
            "help": "comma list of cameras scored per step, reward = their mean (multi-view)"
        },
    )
    video: bool = field(
        default=False,
        metadata={
            "help": "Video-TADPoLe: each env's frames stream to a video session, rewards from "
            "sliding windows (--scorer mock, or --model an AnimateDiff folder such as "
            "`tadpole make-tiny-model DIR --video`)"
        },
    )
    video_window: int | None = field(
        default=None,
        metadata={"help": "with --video: frames per window n (unset: the task's, else 4)"},
    )
    noise_level: Literal["episode", "frame"] = field(
        default="episode",
        metadata={
            "help": "episode: one noise level t per episode for every frame (the authors' "
            "draw); frame: t drawn per frame"
        },
    )
    render_size: int | None = field(
        default=None, metadata={"help": "frame side (unset: 64 on CPU, the task's size on GPU)"}
    )
    render_quality: Literal["paper", "fast"] | None = field(
        default=None, metadata={"help": "render quality (unset: fast on CPU, paper on GPU)"}
    )
    threads: str = field(
        default="auto",
        metadata={
            "help": "CPU threads per process by role, e.g. server=1,learner=1,actor=1 (torch, "
            "OpenMP and BLAS; auto: from the cores available and the processes sharing them)"
        },
    )
    checkpoint_every: int = field(
        default=1000, metadata={"help": "learner checkpoint every N env steps"}
    )
    device: str = field(default="auto", metadata={"help": "device for scorer and learner"})
    seed: int = field(default=0, metadata={"help": "seed of everything"})
    run_dir: str | None = field(
        default=None, metadata={"help": "run folder (unset: runs/TASK-YYYYmmdd-HHMMSS)"}
    )
    resume: str | None = field(
        default=None, metadata={"help": "continue the run in this folder (its run.json)"}
    )
    progress: bool = field(default=True, metadata={"help": "show a live progress bar"})
    ray: str | None = field(
        default=None,
        metadata={
            "help": "run on the Ray cluster at this address (or auto) instead of as local "
            "processes; needs the 'ray' extra"
        },
    )
    resources: list[str] = field(
        default_factory=list,
        metadata={
            "help": "with --ray: resource requests per role, ROLE:KEY=VALUE[,KEY=VALUE] "
            "(roles reward, learner, actor; keys CPU, GPU, memory or a custom resource; "
            "default: GPU=1 for reward and learner where the cluster has GPUs, actor CPU=1)"
        },
    )
    start_timeout_s: float = field(
        default=300.0, metadata={"help": "how long a process may take to become ready"}
    )


@dataclass
class Plan:
    """What will be started, after `auto` choices are made; saved as run.json."""

    config: dict[str, Any]
    scorer: str
    model: str | None
    why: str
    device: str
    preset: str
    render_size: int | None
    render_quality: str
    prompt: str | None = None  # None: the task's default prompt
    variant: str | None = None  # None: the server's default (the paper's formula)
    negative_prompt: str | None = None
    incarnation: int = 0  # bumped on every resume: actor ids stay unique across restarts
    eval_episodes: int = 1  # the TD-MPC config's: the final evaluation's episodes


def _has_cuda() -> bool:
    try:
        import torch

        return bool(torch.cuda.is_available())
    except ImportError:
        return False


def _model_present(model: str) -> bool:
    from tadpole.server.models import ModelNotFoundError, resolve_model_dir

    try:
        resolve_model_dir(model)
        return True
    except ModelNotFoundError:
        return False


def choose_scorer(config: RunConfig, cuda: bool) -> tuple[str, str | None, str]:
    """(scorer, model, why) for the config; `auto` prefers real weights, then the toy model."""
    if config.scorer == "mock":
        return "mock", None, "asked for (--scorer mock)"
    if config.video:  # Video-TADPoLe: an AnimateDiff model, or the mock video scorer
        if config.model:
            return "diffusion", config.model, "asked for (--video --model)"
        if config.scorer == "diffusion":
            raise ValueError(
                "--video --scorer diffusion needs --model: an AnimateDiff folder "
                "(`tadpole make-tiny-model DIR --video` builds a tiny one)"
            )
        return "mock", None, "--video without --model: the mock video scorer stands in"
    if config.scorer == "diffusion" or config.model:
        model = config.model or (
            str(TOY_MODEL) if config.task.startswith("cartpole") else SD_IMAGE_MODEL
        )
        return "diffusion", model, "asked for (--scorer diffusion / --model)"
    if config.task.startswith("cartpole") and (TOY_MODEL / "unet" / "config.json").exists():
        return (
            "diffusion",
            str(TOY_MODEL),
            (
                "the project's toy cartpole model (trained on rendered cartpole frames, shipped "
                "in the package) fits this task and runs on a CPU"
            ),
        )
    if _model_present(SD_IMAGE_MODEL):
        why = f"{SD_IMAGE_MODEL} is in the local Hugging Face cache"
        if not cuda:
            why += " (no GPU: this will be slow)"
        return "diffusion", SD_IMAGE_MODEL, why
    return (
        "mock",
        None,
        (
            f"no diffusion weights found ({SD_IMAGE_MODEL} is not in the local Hugging Face "
            f"cache and no toy model fits {config.task}): the mock scorer stands in; get real "
            f"weights with `hf download {SD_IMAGE_MODEL}`"
        ),
    )


def _close(word: str, choices: list[str], what: str) -> str:
    """`unknown task 'x'; did you mean a, b?` with the closest choices (difflib)."""
    import difflib

    near = difflib.get_close_matches(word, choices, n=4, cutoff=0.5)
    if near:
        return f"unknown {what} {word!r}; did you mean {', '.join(near)}?"
    shown = ", ".join(choices[:8]) + (f", ... ({len(choices)} in all)" if len(choices) > 8 else "")
    return f"unknown {what} {word!r}; choose from {shown}"


def check_config(config: RunConfig) -> None:
    """Refuse a bad task, prompt, variant or model before anything starts: ValueError, one
    line (with close matches for a misspelt name)."""
    from tadpole.actor.envs import list_tasks
    from tadpole.common.defaults import VARIANTS

    tasks = list_tasks()
    if config.task not in tasks:
        raise ValueError(_close(config.task, tasks, "task"))
    if config.prompt is not None and not config.prompt.strip():
        raise ValueError("--prompt is empty: give the behaviour in words, e.g. 'a person walking'")
    if config.variant is not None and config.variant not in VARIANTS:
        raise ValueError(_close(config.variant, list(VARIANTS), "reward variant"))
    if config.negative_prompt is not None and not config.negative_prompt.strip():
        raise ValueError("--negative-prompt is empty")
    if config.variant == "contrastive" and config.negative_prompt is None:
        toy = config.model in (None, str(TOY_MODEL)) and config.task.startswith("cartpole")
        if not toy or config.scorer == "mock":
            raise ValueError("--variant contrastive needs --negative-prompt (what to avoid)")
    if config.model is not None and config.scorer != "mock":
        from tadpole.server.models import resolve_model_dir

        resolve_model_dir(config.model)  # ModelNotFoundError (a FileNotFoundError), one line


def make_plan(config: RunConfig, cuda: bool | None = None) -> Plan:
    """The run's plan; `cuda` says whether the processes will have a GPU (default: this host)."""
    cuda = _has_cuda() if cuda is None else cuda
    scorer, model, why = choose_scorer(config, cuda)
    device = config.device if config.device != "auto" else ("cuda" if cuda else "cpu")
    preset = config.preset or ("cpu-small" if device == "cpu" else "")
    prompt, variant, negative = config.prompt, config.variant, config.negative_prompt
    if model == str(TOY_MODEL) and variant is None:  # what the toy model is good at (issue 8)
        prompt = prompt or TOY_PROMPT
        variant, negative = "contrastive", negative or TOY_NEGATIVE_PROMPT
    tdmpc = tdmpc_config(config, preset)  # refuses bad --set items before anything starts
    if config.steps is None:
        config = dataclasses.replace(config, steps=tdmpc.train_steps)
    if config.threads != "auto":  # a bad --threads fails here, in one line
        parse_budget(config.threads, budget_for(1, 1))
    return Plan(
        eval_episodes=tdmpc.eval_episodes,
        config=dataclasses.asdict(config),
        scorer=scorer,
        model=model,
        why=why,
        device=device,
        preset=preset,
        render_size=config.render_size or (64 if device == "cpu" else None),
        render_quality=config.render_quality or ("fast" if device == "cpu" else "paper"),
        prompt=prompt,
        variant=variant,
        negative_prompt=negative,
    )


def tdmpc_config(config: RunConfig, preset: str) -> Any:
    """The learner's TD-MPC config for this run (the preset with the --set overrides):
    the runner reads train_steps and eval_episodes from it. ValueError for a bad --set."""
    from tadpole.learner.config import LearnConfig

    return LearnConfig(task=config.task, preset=preset or None, set=list(config.set)).tdmpc()


def actor_episode_steps(c: RunConfig) -> int | None:
    """Agent steps per episode as this run's actors take them (their action repeat and
    --max-steps), so the learner says the same; None where only a built env knows."""
    import math

    from tadpole.actor.envs import task_spec
    from tadpole.common.tasks import task_sizes

    sizes, spec = task_sizes(c.task), task_spec(c.task)
    repeat = c.action_repeat or default_action_repeat(c.task)
    steps = None
    if sizes is not None:  # sizes.episode_steps is at the task's own action repeat
        control = sizes.episode_steps * spec.action_repeat  # simulator steps per episode
        steps = math.ceil(control / repeat) if repeat else sizes.episode_steps
    if c.episode_steps:
        steps = min(steps, c.episode_steps) if steps else c.episode_steps
    return steps


def default_action_repeat(task: str) -> int | None:
    """TD-MPC's cartpole setting is 8; other tasks keep their own (None)."""
    return 8 if task.startswith("cartpole-") else None


# --- processes -----------------------------------------------------------------------------


class Child:
    """One supervised process with its log file and (optional) port file.

    Its argv is built from the run's config by `build(child)` at every start, so a restart
    gets the same port it had (`bound_port`) or, for an actor, a new id (`restarts`). It is
    started with no Python between fork and exec (gRPC threads live in this process): in its
    own process group (a terminal's Ctrl-C reaches the runner only; it stops children in
    order), through `tadpole.common.lifeline`, which gives it SIGTERM if the runner dies.
    """

    def __init__(
        self,
        name: str,
        build: Callable[[Child], list[str]],
        run_dir: Path,
        port_file: Path | None = None,
        env: dict[str, str] | None = None,
    ):
        self.name = name
        self.build = build
        self.argv: list[str] = []
        self.env = dict(env or {})
        self.log_path = run_dir / "logs" / f"{name}.log"
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self.port_file = port_file
        self.proc: subprocess.Popen[bytes] | None = None
        self.restarts = 0
        self.bound_port = 0
        self.terminated = False

    def start(self) -> None:
        self.terminated = False
        if self.port_file is not None:
            self.port_file.unlink(missing_ok=True)
        self.argv = self.build(self)
        log = open(self.log_path, "ab")  # noqa: SIM115 - the child holds it
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "HF_HUB_OFFLINE": "1", **self.env}
        self.proc = subprocess.Popen(
            lifeline.wrap(self.argv), stdout=log, stderr=subprocess.STDOUT, env=env,
            process_group=0, close_fds=True,
        )  # fmt: skip
        log.close()
        (self.log_path.parent / f"{self.name}.pid").write_text(f"{self.proc.pid}\n")

    def restart(self) -> None:
        """Start again after an unexpected exit: on the same port, or as a new actor id."""
        self.restarts += 1
        self.start()

    def port(self, timeout_s: float) -> int:
        """Wait for the child's port file (it is written once the child listens)."""
        assert self.port_file is not None
        until = time.monotonic() + timeout_s
        while time.monotonic() < until:
            if self.port_file.exists():
                self.bound_port = int(self.port_file.read_text())
                return self.bound_port
            self.check()
            time.sleep(0.05)
        raise TimeoutError(f"{self.name} did not listen within {timeout_s:.0f} s")

    def check(self) -> None:
        """Raise if the child has exited unexpectedly."""
        assert self.proc is not None
        code = self.proc.poll()
        if code is not None:
            raise ChildFailed(self, code)

    def terminate(self) -> None:
        """SIGTERM, once: a second one tells our processes to quit at once, unflushed."""
        if self.proc is not None and self.proc.poll() is None and not self.terminated:
            self.terminated = True
            self.proc.send_signal(signal.SIGTERM)

    def stop(self, timeout_s: float = 30.0) -> int | None:
        """SIGTERM (unless sent already), wait, then SIGKILL. Returns the exit code."""
        if self.proc is None or self.proc.poll() is not None:
            return None if self.proc is None else self.proc.returncode
        self.terminate()
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()

    def tail(self, lines: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


class RunFailed(RuntimeError):
    """A process of the run failed for good; the message says which and where its log is."""


class ChildFailed(RunFailed):
    def __init__(self, child: Child, code: int):
        super().__init__(
            f"{child.name} exited with code {code}; last lines of {child.log_path}:\n{child.tail()}"
        )
        self.child = child


def _py(*args: str) -> list[str]:
    return [sys.executable, *args]


class Run:
    """Starts, watches and stops the processes of one run."""

    def __init__(self, plan: Plan, run_dir: Path):
        self.plan = plan
        self.cfg = RunConfig(**plan.config)
        self.run_dir = run_dir
        self.ports = run_dir / "ports"
        self.ports.mkdir(parents=True, exist_ok=True)
        self.servers: list[Child] = []
        self.learner: Child | None = None
        self.actors: list[Child] = []
        self._steps = 0
        self.learner_info: Any = None  # the last LearnerInfo (learner_steps polls it)
        self._learner_channel: Any = None
        self._learner_stub: Any = None
        auto = budget_for(self.cfg.reward_replicas, self.cfg.actors * self.cfg.envs_per_actor)
        self.threads: ThreadBudget = (
            auto if self.cfg.threads == "auto" else parse_budget(self.cfg.threads, auto)
        )

    # -- start ------------------------------------------------------------------------------

    def server_argv(self, i: int, port: int = 0) -> list[str]:
        p = self.plan
        port_file = str(self.ports / f"reward-{i}")
        image = "mock" if self.cfg.video else p.scorer  # --video: the image model is unused
        argv = _py("-m", "tadpole", "serve", "--port", str(port), "--port-file", port_file,
                   "--scorer", image, "--device", p.device)  # fmt: skip
        if self.cfg.video:
            argv += ["--video-scorer", p.scorer]
            if p.model:
                argv += ["--video-model", p.model]
        elif p.model:
            argv += ["--model", p.model]
        if p.variant:
            argv += ["--variant", p.variant]
        if p.negative_prompt:
            argv += ["--negative-prompt", p.negative_prompt]
        return argv

    def learner_argv(self, port: int = 0) -> list[str]:
        c = self.cfg
        argv = _py("-m", "tadpole.learner.process", "--task", c.task, "--run-dir",
                   str(self.run_dir), "--port", str(port), "--port-file",
                   str(self.ports / "learner"), "--device", self.plan.device, "--seed",
                   str(c.seed), "--checkpoint-every", str(c.checkpoint_every),
                   "--threads", str(self.threads.learner))  # fmt: skip
        if self.plan.preset:
            argv += ["--preset", self.plan.preset]
        episode = actor_episode_steps(c)
        if episode:
            argv += ["--episode-steps", str(episode)]
        # The run's length is the learner's train_steps too: one number, no updates past it.
        argv += ["--set", *c.set, f"train_steps={c.steps}"]
        if self.plan.prompt:
            argv += ["--prompt", self.plan.prompt]
        return argv

    def actor_id(self, i: int) -> str:
        return f"actor-{i}" + (f".r{self.plan.incarnation}" if self.plan.incarnation else "")

    def actor_argv(
        self, i: int, reward: str, learner: str, actor_id: str | None = None
    ) -> list[str]:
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
        repeat = c.action_repeat or default_action_repeat(c.task)
        if repeat:
            argv += ["--action-repeat", str(repeat)]
        if p.prompt:
            argv += ["--prompt", p.prompt]
        return argv

    def start(self) -> None:
        import grpc

        from tadpole.health import wait_serving

        timeout = self.cfg.start_timeout_s
        budget = self.threads
        for i in range(self.cfg.reward_replicas):
            child = Child(
                f"reward-{i}",
                self._server_builder(i),
                self.run_dir,
                self.ports / f"reward-{i}",
                env_for(budget.server),
            )
            child.start()
            self.servers.append(child)
        self.learner = Child(
            "learner",
            lambda c: self.learner_argv(c.bound_port),
            self.run_dir,
            self.ports / "learner",
            env_for(budget.learner),
        )
        self.learner.start()
        addresses = [f"127.0.0.1:{s.port(timeout)}" for s in self.servers]
        for s, address in zip(self.servers, addresses, strict=True):
            with grpc.insecure_channel(address) as channel:
                self._wait(
                    lambda: wait_serving(channel, "tadpole.v1.RewardService", 1.0), s, timeout
                )
        learner = f"127.0.0.1:{self.learner.port(timeout)}"
        self.reward_address = ",".join(addresses)
        self.learner_address = learner
        for i in range(self.cfg.actors):
            child = Child(self.actor_id(i), self._actor_builder(i), self.run_dir,
                          env=env_for(budget.actor))  # fmt: skip
            child.start()
            self.actors.append(child)

    def _server_builder(self, i: int) -> Callable[[Child], list[str]]:
        def build(child: Child) -> list[str]:
            return self.server_argv(i, child.bound_port)  # a restart keeps its port

        return build

    def _actor_builder(self, i: int) -> Callable[[Child], list[str]]:
        def build(child: Child) -> list[str]:
            # A restarted actor runs under a new id: its unsent episodes died with it.
            name = self.actor_id(i) + (f"~{child.restarts}" if child.restarts else "")
            return self.actor_argv(i, self.reward_address, self.learner_address, name)

        return build

    def stop_actors(self) -> None:
        """Stop the training actors (each flushes its acknowledged episodes first)."""
        for actor in self.actors:
            actor.stop(60.0)

    def _wait(self, probe, child: Child, timeout: float) -> None:
        until = time.monotonic() + timeout
        while True:
            try:
                probe()
                return
            except TimeoutError:
                child.check()
                if time.monotonic() > until:
                    raise TimeoutError(f"{child.name} not ready within {timeout:.0f} s") from None

    # -- watch ------------------------------------------------------------------------------

    def learner_steps(self) -> int:
        """Env steps the learner holds (the last known count while it restarts)."""
        import grpc

        from tadpole.protos import learner_pb2, learner_pb2_grpc

        if self._learner_stub is None:  # one channel; it reconnects across learner restarts
            self._learner_channel = grpc.insecure_channel(self.learner_address)
            self._learner_stub = learner_pb2_grpc.LearnerServiceStub(self._learner_channel)
        from tadpole.common.auth import TOKEN_ENV
        from tadpole.common.channels import auth_metadata

        metadata = auth_metadata(os.environ.get(TOKEN_ENV) or None)  # the children's token
        try:
            info = self._learner_stub.GetInfo(
                learner_pb2.LearnerInfoRequest(), timeout=5.0, metadata=metadata
            )
            self._steps = int(info.env_steps)
            self.learner_info = info  # the progress line reads the actors' steps from it
        except grpc.RpcError as e:
            if e.code() in (grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.PERMISSION_DENIED):
                raise RunFailed(f"the learner refused the run's own call: {e.details()}") from None
        return self._steps

    def check(self) -> None:
        """Restart a child that died (same port; an actor under a new id), up to a limit."""
        for child in [*self.servers, *([self.learner] if self.learner else []), *self.actors]:
            assert child.proc is not None
            code = child.proc.poll()
            if code is None:
                continue
            if child.restarts >= MAX_RESTARTS:
                raise ChildFailed(child, code)
            print(
                f"tadpole run: {child.name} exited with code {code}; restarting it "
                f"({child.restarts + 1} of {MAX_RESTARTS})",
                flush=True,
            )
            child.restart()

    def eval_episode(self) -> int:
        """The final evaluation: `eval_episodes` episodes (the TD-MPC config's; noise-free
        actions, videos) by one eval-only actor, run to their end. The learner writes their
        success rate to eval.csv as one round."""
        p = self.plan
        name = f"eval.r{p.incarnation}"

        def build(child: Child) -> list[str]:
            argv = self.actor_argv(
                len(self.actors), self.reward_address, self.learner_address, name
            )
            return argv + ["--eval-only", "--episodes", str(p.eval_episodes)]

        child = Child(name, build, self.run_dir, env=env_for(self.threads.actor))
        child.start()
        assert child.proc is not None
        code = child.proc.wait()
        if code != 0:
            raise ChildFailed(child, code)
        return code

    # -- stop -------------------------------------------------------------------------------

    def stop(self) -> dict[str, int | None]:
        """Actors first (they flush to the learner), then the learner, then the servers."""
        codes: dict[str, int | None] = {}
        for group in (self.actors, [self.learner] if self.learner else [], self.servers):
            for child in group:
                child.terminate()
            for child in group:
                codes[child.name] = child.stop(60.0)
        if self._learner_channel is not None:
            self._learner_channel.close()
        return codes


# --- progress, metrics, plot ---------------------------------------------------------------


def read_metrics(run_dir: Path) -> list[dict[str, str]]:
    path = run_dir / "metrics.csv"
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def read_evaluations(run_dir: Path) -> list[dict[str, str]]:
    """The learner's evaluation rounds (eval.csv): success rate over `episodes` each."""
    path = run_dir / "eval.csv"
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _mean(rows: list[dict[str, str]], key: str, last: int = 10) -> float:
    values = [float(r[key]) for r in rows[-last:] if r.get(key) not in (None, "")]
    return sum(values) / len(values) if values else float("nan")


def eval_panel(task: str) -> tuple[str, str]:
    """The eval.csv column the plot shows per evaluation round, and the panel's title: the
    success rate where the task reports success (Meta-World), else the mean ground-truth
    return (dm_control tasks have no success signal: a rate would read 0 however well)."""
    if reports_success(task):
        return "success_rate", "evaluation success rate (n = episodes)"
    return "gt_return", "evaluation gt return, round mean (n = episodes)"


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
        for kind, style in (("train", "o"), ("eval", "s")):
            sel = [r for r in rows if r["kind"] == kind]
            if sel:
                ax.plot([int(float(r["env_steps"])) for r in sel], [float(r[key]) for r in sel],
                        style, ms=3 if kind == "train" else 6, label=kind)  # fmt: skip
        if seed_steps:
            ax.axvline(seed_steps, color="grey", ls="--", lw=1, label="end of random seeding")
        ax.set_title(title)
        ax.set_xlabel("env steps received by the learner")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if rounds:  # each evaluation round's success rate (or mean return), with its episode count
        ax = axes[2]
        column, title = eval_panel(task)
        xs = [int(float(r["env_steps"])) for r in rounds]
        ys = [float(r[column]) for r in rounds]
        ax.plot(xs, ys, "D-", ms=5)
        for x, y, r in zip(xs, ys, rounds, strict=True):
            ax.annotate(f"n={r['episodes']}", (x, y), textcoords="offset points", xytext=(0, 6),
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


class _Progress:
    """A live bar on a terminal; in a log file, one plain line every 15 s.

    Steps are the actors' env steps as they take them (the learner counts their Act calls),
    not the steps of episodes received, so the bar moves within an episode. Rates are over the
    last 30 s. Each env step scores one frame per camera view. The line says what the learner
    is doing: random seeding, catching up on updates, or training as the steps come.
    """

    def __init__(self, run: Run, total: int, start_steps: int):
        self.run, self.total = run, total
        self.tty = sys.stderr.isatty()
        self.samples: list[tuple[float, int]] = [(time.monotonic(), start_steps)]
        self.last_line = 0.0
        self.bar = None
        if run.cfg.progress and self.tty:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=min(start_steps, total), unit="step",
                            dynamic_ncols=True)  # fmt: skip

    def update(self, steps: int) -> None:
        now = time.monotonic()
        info = getattr(self.run, "learner_info", None)
        learner = ""
        if info is not None:
            steps = max(steps, int(info.acted_steps))  # actors' steps, received or not
            learner = " | " + _learner_doing(info)
        self.samples = [(t, n) for t, n in self.samples if now - t < 30.0] + [(now, steps)]
        (t0, s0), (t1, s1) = self.samples[0], self.samples[-1]
        rate = (s1 - s0) / max(t1 - t0, 1e-6)
        views = len(self.run.cfg.cameras.split(",")) if self.run.cfg.cameras else 1
        rows = [r for r in read_metrics(self.run.run_dir) if r["kind"] == "train"]
        text, gt = _mean(rows, "text_return"), _mean(rows, "gt_return")
        status = (
            f"episodes {len(rows)} | env steps/s {rate:.1f} | frames scored/s {rate * views:.1f} | "
            f"text reward {text:.2f} | gt return {gt:.1f}{learner}"
        )
        if self.bar is not None:
            self.bar.set_postfix_str(status, refresh=False)
            self.bar.n = min(steps, self.total)
            self.bar.refresh()
        elif self.run.cfg.progress and now - self.last_line >= 15.0:
            self.last_line = now
            print(f"tadpole run: {steps}/{self.total} env steps | {status}", flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _learner_doing(info: Any) -> str:
    """`seeding 600/1000` | `catch-up updates 618/1000` | `updates 1200`, from LearnerInfo."""
    acted, seed = int(info.acted_steps), int(info.seed_steps)
    updates, target = int(info.updates), int(info.updates_target)
    if acted < seed:
        return f"random seeding {acted}/{seed}"
    if target - updates > 50:  # behind: the catch-up burst after seeding, or a slow learner
        return f"catch-up updates {updates}/{target}"
    return f"updates {updates}"


def execute(plan: Plan, run_dir: Path, run: Run | None = None) -> int:
    """Run the plan to its end with local processes, or with `run` (e.g. a Ray job)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "run.json").write_text(json.dumps(dataclasses.asdict(plan), indent=2) + "\n")
    cfg = RunConfig(**plan.config)
    total = int(cfg.steps or 0)  # make_plan / resume_plan set it
    what = plan.scorer + (f" ({plan.model})" if plan.model else "")
    print(f"tadpole run: {cfg.task} for {total} env steps; run folder {run_dir}", flush=True)
    print(f"tadpole run: scorer {what}: {plan.why}", flush=True)
    if plan.prompt or plan.variant:
        reward = f"prompt {plan.prompt or 'the task default'!r}"
        if plan.variant:
            reward += f", {plan.variant} reward"
        if plan.negative_prompt:
            reward += f" against {plan.negative_prompt!r}"
        print(f"tadpole run: {reward}", flush=True)
    if plan.preset == "cpu-small":
        print(
            "tadpole run: TD-MPC preset cpu-small (a small CPU preset, not the paper's)", flush=True
        )
    seed_steps = int(tdmpc_config(cfg, plan.preset).seed_steps)
    if total <= seed_steps:
        print(
            f"tadpole run: note: {total} env steps end within random seeding ({seed_steps} "
            f"steps of random actions): nothing is trained; to learn, give --steps above "
            f"{seed_steps} or lower it with --set seed_steps=N",
            flush=True,
        )
    run = run if run is not None else Run(plan, run_dir)
    if isinstance(run, Run):
        print(f"tadpole run: threads {run.threads.describe()}", flush=True)
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    code = 0
    try:
        run.start()
        steps = run.learner_steps()
        progress = _Progress(run, total, steps)
        while steps < total and not stop.wait(1.0):
            run.check()
            steps = run.learner_steps()
            progress.update(steps)
        progress.close()
        if not stop.is_set():
            print(
                f"tadpole run: training steps done; final evaluation ({plan.eval_episodes} "
                f"episode(s))",
                flush=True,
            )
            run.stop_actors()  # stop training first so evaluation sees the final model
            run.eval_episode()
        else:
            print("\ntadpole run: interrupted; stopping cleanly", flush=True)
            code = 130
    except (RunFailed, TimeoutError) as e:
        print(f"tadpole run: {e}", file=sys.stderr, flush=True)
        code = 1
    finally:
        codes = run.stop()
        for s, handler in previous.items():
            signal.signal(s, handler)
    bad = {name: c for name, c in codes.items() if c not in (0, None)}
    if bad and code == 0:
        print(f"tadpole run: processes exited uncleanly: {bad}", file=sys.stderr)
        code = 1
    out = plot(run_dir)
    rows = read_metrics(run_dir)
    evals = [r for r in rows if r["kind"] == "eval"]
    videos = sorted((run_dir / "videos").glob("*.mp4")) if (run_dir / "videos").exists() else []
    rounds = read_evaluations(run_dir)
    if rounds:
        last = rounds[-1]
        rate = (
            f"success rate {float(last['success_rate']):.2f}, " if reports_success(cfg.task) else ""
        )
        print(
            f"tadpole run: {len(rounds)} evaluation round(s) in {run_dir / 'eval.csv'}; the last "
            f"({last['source']}, at {last['env_steps']} env steps): {rate}mean gt return "
            f"{float(last['gt_return']):.1f} over {last['episodes']} episode(s)",
            flush=True,
        )
    print(
        f"tadpole run: {len(rows) - len(evals)} training and {len(evals)} evaluation episodes; "
        f"last eval gt return {float(evals[-1]['gt_return']) if evals else float('nan'):.1f}; "
        f"plot {out}; {len(videos)} videos in {run_dir / 'videos'}",
        flush=True,
    )
    return code


def resume_plan(run_dir: Path, config: RunConfig, argv_steps: bool) -> Plan:
    """The run's saved plan, one incarnation on; `argv_steps`: --steps was given anew."""
    doc = json.loads((run_dir / "run.json").read_text())
    plan = Plan(**doc)
    plan.incarnation += 1
    if argv_steps:
        plan.config["steps"] = config.steps
    return plan


def given_options(argv: list[str]) -> set[str]:
    """The RunConfig fields given on the command line, in any form argparse takes
    (`--steps 5000`, `--steps=5000`, an unambiguous prefix)."""
    parser = build_parser()
    for action in parser._actions:
        action.default = argparse.SUPPRESS
    return set(vars(parser.parse_args(argv)))


def build_parser() -> argparse.ArgumentParser:
    """`tadpole run` flags, one per RunConfig field."""
    parser = ArgumentParser(prog="tadpole run", description=RunConfig.__doc__)
    add_arguments(parser, RunConfig)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_from_args(args, argv if argv is not None else sys.argv[1:])


def run_from_args(args: argparse.Namespace, argv: list[str]) -> int:
    config = from_args(RunConfig, args)
    try:  # nothing has started and no run folder exists yet
        if not config.resume:
            check_config(config)
            tdmpc_config(config, config.preset or "")  # a bad --set item
        if config.threads != "auto":
            parse_budget(config.threads, budget_for(1, 1))  # a bad --threads item
    except (ValueError, FileNotFoundError) as e:  # FileNotFoundError: ModelNotFoundError
        print(f"tadpole run: {e}", file=sys.stderr)
        return 2
    plan: Plan | None
    if config.resume:
        run_dir = Path(config.resume)
        if not (run_dir / "run.json").exists():
            print(f"tadpole run: {run_dir} has no run.json to resume", file=sys.stderr)
            return 2
        plan = resume_plan(run_dir, config, "steps" in given_options(argv))
    else:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        run_dir = Path(config.run_dir or f"runs/{config.task}-{stamp}")
        if (run_dir / "run.json").exists():
            print(f"tadpole run: {run_dir} holds a run; use --resume {run_dir}", file=sys.stderr)
            return 2
        plan = None
    if config.ray:
        return _execute_on_ray(config, plan, run_dir)
    plan = plan or make_plan(config)
    return execute(plan, run_dir)


def _execute_on_ray(config: RunConfig, plan: Plan | None, run_dir: Path) -> int:
    """`--ray ADDRESS`: the same plan and run folder, with Ray placing the processes."""
    try:
        from tadpole import cluster
    except ImportError:
        print("tadpole run: --ray needs the 'ray' extra: pip install 'tadpole-rl[ray]'",
              file=sys.stderr)  # fmt: skip
        return 2
    try:
        requested = cluster.parse_resources(config.resources)
    except ValueError as e:
        print(f"tadpole run: {e}", file=sys.stderr)
        return 2
    total = cluster.connect(config.ray or "auto")
    resources = {**cluster.default_resources(total), **requested}
    if plan is None:
        plan = make_plan(config, cuda=any(r.get("GPU", 0) > 0 for r in resources.values()))
    return execute(plan, run_dir, cluster.RayRun(plan, run_dir, resources))


if __name__ == "__main__":
    raise SystemExit(main())
