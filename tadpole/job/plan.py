"""The job's plan: `tadpole run`'s config, the choices `auto` makes, and resuming.

`RunConfig` is what the command line gives; `Plan` is what will run (the scorer, model,
device and preset chosen), saved as RUN_DIR/run.json; `resume_plan` merges run.json with the
flags given again. `tadpole.job.checks` refuses a bad value in one line before anything starts.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from tadpole.common.defaults import RunNormalization, TermNormalization
from tadpole.common.threads import budget_for, parse_budget
from tadpole.config import parse
from tadpole.job.checks import check_counts
from tadpole.models import packaged

TOY_MODEL = Path(__file__).resolve().parent.parent / "models" / "toy-cartpole"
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
    scorer: Literal["auto", "mock", "diffusion", "clip"] = field(
        default="auto",
        metadata={
            "help": "auto: real weights when present, else the shipped toy model for "
            "cartpole, else the mock scorer (it says which and why); clip: VLM-RM's CLIP "
            "reward (--model a CLIP folder or Hub id)"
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
    normalization: TermNormalization | None = field(
        default=None,
        metadata={
            "help": "the reward server's pointwise normalisation f (see tadpole serve; unset: "
            "the server's, or direct with --reward-norm minmax|standardize)"
        },
    )
    reward_norm: RunNormalization = field(
        default="none",
        metadata={
            "help": "the learner's empirical normalisation of the text reward over the run's "
            "statistics (see tadpole learn): acts on the direct-scaled reward, so the server "
            "is asked for normalization direct"
        },
    )
    clip_baseline: str | None = field(
        default=None,
        metadata={"help": "with --scorer clip: VLM-RM's baseline prompt (unset: the server's)"},
    )
    clip_alpha: float | None = field(
        default=None,
        metadata={"help": "with --scorer clip: VLM-RM's alpha in [0, 1] (unset: the server's)"},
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
    explain_videos: bool = field(
        default=False,
        metadata={
            "help": "also write videos/explained/: each evaluation frame with its `tadpole "
            "explain` strip beside it, at the episode's noise level (one Explain request per "
            "frame)"
        },
    )
    noise_level: Literal["episode", "frame"] = field(
        default="episode",
        metadata={
            "help": "episode: one noise level t per episode for every frame (the authors' "
            "draw); frame: t drawn per frame"
        },
    )
    noise_range: tuple[int, int] | None = field(
        default=None,
        metadata={
            "help": "noise-level range LOW HIGH of t for the actors' requests (unset: the "
            "task's, the paper's [400, 500); the authors' README runs Meta-World with "
            "--noise-range 500 600)"
        },
    )
    sky: str | None = field(
        default=None,
        metadata={
            "help": "skybox PNG for the Humanoid and Dog scenes, e.g. the authors' "
            "custom_envs/common_assets/skybox.png (unset: the procedural sky)"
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
    on_node_loss: Literal["wait", "stop"] = field(
        default="wait",
        metadata={
            "help": "with --ray, when a lost node's processes find no room on the nodes left: "
            "wait for a node to join, or stop the run (continue it with --resume)"
        },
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
    eval_episodes: int = 1  # the TD-MPC config's: the final evaluation's episodes, every backend
    changed: list[str] = field(default_factory=list)  # flags a resume changed (it prints them)
    sky: str = "the task's own"  # which sky the scenes have: procedural, or a file and its hash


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
    if config.scorer == "clip":  # VLM-RM's baseline; no video counterpart (see server/clip.py)
        if config.video:
            raise ValueError("--scorer clip scores images: it has no --video counterpart")
        from tadpole.common.defaults import CLIP_MODEL

        return "clip", config.model or CLIP_MODEL, "asked for (--scorer clip)"
    if config.video:  # Video-TADPoLe: an AnimateDiff model, or the mock video scorer
        if config.model:
            return "diffusion", packaged(config.model), "asked for (--video --model)"
        if config.scorer == "diffusion":
            raise ValueError(
                "--video --scorer diffusion needs --model: an AnimateDiff folder "
                "(`tadpole make-tiny-model DIR --video` builds a tiny one)"
            )
        return "mock", None, "--video without --model: the mock video scorer stands in"
    if config.scorer == "diffusion" or config.model:
        model = packaged(config.model) or (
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
        sky=sky_in_use(config.task, config.sky),
    )


def sky_in_use(task: str, sky: str | None) -> str:
    """Which sky the task's scenes will have (checked now: a bad file fails before anything
    starts); ValueError for a sky given to a task without the TADPoLe scene."""
    from tadpole.actor import textures

    scene = task.split("-")[0] in ("humanoid", "dog")
    if sky and not scene:
        raise ValueError(f"--sky is for the Humanoid and Dog scenes; {task} has its own sky")
    if not scene:
        return "the task's own"
    if sky:
        textures.read_sky(sky)
    return textures.sky_description(sky or None)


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


# --- resume --------------------------------------------------------------------------------

FIXED = {
    "task": "the run's replay, checkpoint and episode log are this task's",
    "preset": "the checkpoint's model has this preset's sizes",
    "action_repeat": "the replay holds episodes at this action repeat",
    "episode_steps": "the replay holds episodes of this length",
    "video": "the run's reward is scored this way",
    "video_window": "the run's reward is scored over this window",
    "cameras": "the run's reward is scored from these views",
    "scorer": "the run's reward comes from this scorer",
    "model": "the run's reward comes from this model",
    "variant": "the run's reward is this variant",
    "prompt": "the run's reward is for this prompt",
    "negative_prompt": "the run's reward is against this prompt",
    "noise_level": "the run's reward draws its noise levels this way",
    "noise_range": "the run's reward draws its noise levels from this range",
    "sky": "the run's reward is scored on frames with this sky",
    "normalization": "the run's reward is normalised this way",
    "reward_norm": "the run's running reward statistics are of this normalisation",
    "clip_baseline": "the run's reward is against this baseline prompt",
    "clip_alpha": "the run's reward is projected with this alpha",
    "render_size": "the run's reward is scored on frames of this size",
    "render_quality": "the run's reward is scored on frames of this quality",
    "run_dir": "--resume names the run folder",
}
"""Flags that cannot change on resume, and why (start a new run to change them)."""


def saved_config(plan: Plan) -> RunConfig:
    """The RunConfig a plan saved (run.json holds tuples as lists)."""
    hints = typing.get_type_hints(RunConfig)
    values: dict[str, Any] = {
        k: tuple(v) if isinstance(v, list) and "tuple" in str(hints[k]) else v
        for k, v in plan.config.items()
    }
    return RunConfig(**values)


def resume_plan(run_dir: Path, argv: list[str], cuda: bool | None = None) -> Plan:
    """The run's saved plan, one incarnation on, with the flags of `argv` parsed over its
    config (a flag given wins). ValueError, one line, for a flag that cannot change."""
    doc = json.loads((run_dir / "run.json").read_text())
    plan = Plan(**doc)
    plan.incarnation += 1
    old = saved_config(plan)
    new = parse(RunConfig, argv, prog="tadpole run", default=old)
    changes = {
        f.name: getattr(new, f.name)
        for f in dataclasses.fields(RunConfig)
        if f.name != "resume" and getattr(new, f.name) != getattr(old, f.name)
    }
    for name in changes:
        if name in FIXED:
            flag = "--" + name.replace("_", "-")
            raise ValueError(f"{flag} cannot change on resume: {FIXED[name]} (start a new run)")
    if "set" in changes:  # the new items come last: they win
        changes["set"] = [*old.set, *changes["set"]]
    config = dataclasses.replace(old, **changes)
    check_counts(config)
    tdmpc = tdmpc_config(config, plan.preset)  # a bad --set item
    if config.threads != "auto":
        parse_budget(config.threads, budget_for(1, 1))
    if "device" in changes:
        auto = "cuda" if (_has_cuda() if cuda is None else cuda) else "cpu"
        plan.device = config.device if config.device != "auto" else auto
    plan.eval_episodes = tdmpc.eval_episodes
    plan.config = dataclasses.asdict(config)
    plan.changed = sorted(changes)
    return plan
