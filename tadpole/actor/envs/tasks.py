"""The task registry: every task variant's `TaskSpec` (family, scene, camera, episode length,
noise range, prompt), the task names, and the actor's step reward.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

RenderQuality = Literal["paper", "fast"]
CameraRef = int | str
Family = Literal["tadpole", "suite", "metaworld"]

# Noise levels: the paper's image goal-task range, which it reuses for Meta-World (the authors'
# example commands pass 500 instead).
_IMAGE_NOISE_RANGE = (400, 500)


@dataclass(frozen=True)
class TaskSpec:
    """Everything that defines one task variant; ``make_env`` arguments override some fields."""

    name: str  # public name, e.g. "humanoid-walk" or "mw-door-open"
    family: Family  # "tadpole": modified dm_control; "suite": plain dm_control; "metaworld"
    domain: str  # dm_control domain ("humanoid", "dog", ...) or "metaworld"
    task: str  # dm_control task ("walk") or Meta-World v3 env name ("door-open-v3")
    prompt: str  # default text prompt for the diffusion reward
    render_size: tuple[int, int]  # (height, width) of reward frames
    camera: CameraRef  # reward camera: name or id (camera 0 for dm_control)
    action_repeat: int  # simulator control steps per agent step
    episode_steps: int | None  # simulator control steps per episode; None: the suite's own limit
    success_bonus: float  # weight of the sparse success signal added to the text reward
    flipped_cameras: tuple[str, ...] = ()  # cameras whose frames come out upside-down: flipped
    # Cameras moved to a new position (orientation kept) before rendering, by name.
    moved_cameras: tuple[tuple[str, tuple[float, float, float]], ...] = ()
    # Noise-level range [low, high) of the diffusion timestep t the task's frames are scored at.
    noise_range: tuple[int, int] = _IMAGE_NOISE_RANGE


# --- task registry --------------------------------------------------------------------------

_HUMANOID_SIZE = (480, 480)
_DOG_SIZE = (512, 512)
_METAWORLD_SIZE = (448, 448)
_SUITE_SIZE = (64, 64)

_TADPOLE_EPISODE_STEPS = 300  # humanoid 7.5 s at 0.025 s, dog 4.5 s at 0.015 s
_METAWORLD_AGENT_STEPS = 200
_DEFAULT_ACTION_REPEAT = 2
_METAWORLD_SUCCESS_BONUS = 2.0

# Meta-World's corner cameras are rolled upside down (they were made for mujoco-py's bottom-up
# pixel readout); the authors' frames are these renders flipped vertically.
_METAWORLD_FLIPPED = ("corner", "corner2", "corner3", "corner4")
# The authors move corner2 (default pos (1.3, -0.2, 1.1)) closer, keeping its orientation; in
# Meta-World v3 that is exactly corner4's pose. The default pose's view is much wider.
_METAWORLD_MOVED = (("corner2", (0.75, 0.075, 0.7)),)

# A Meta-World task's noise-level range can be set on its own here (default: the paper's).
_METAWORLD_NOISE_RANGES: Mapping[str, tuple[int, int]] = {}  # task -> range; default: the paper

_TADPOLE_PROMPTS = {
    ("humanoid", "stand"): "a person standing",
    ("humanoid", "walk"): "a person walking",
    ("humanoid", "run"): "a person running",
    ("dog", "stand"): "a dog standing",
    ("dog", "walk"): "a dog walking",
    ("dog", "trot"): "a dog trotting",
    ("dog", "run"): "a dog running",
}

_METAWORLD_PROMPTS = {
    "door-open": "opening a door",
    "door-close": "closing a door",
    "drawer-open": "opening a drawer",
    "drawer-close": "closing a drawer",
    "window-open": "opening a window",
    "window-close": "closing a window",
    "coffee-push": "pushing a white mug towards the coffee machine",
    "button-press": "pressing a button",
    "soccer": "pushing a soccer ball into the net",
    "peg-insert-side": "inserting a peg into the slot",
    "shelf-place": "placing an object on the shelf",
    "lever-pull": "pulling a lever",
}

# Suite domains whose actions or episodes are unbounded (no [-1, 1] rescaling, no time limit).
_UNSUPPORTED_SUITE_DOMAINS = frozenset({"lqr"})

_GERUNDS = {
    "walk": "walking",
    "run": "running",
    "stand": "standing",
    "trot": "trotting",
    "hop": "hopping",
    "swim": "swimming",
    "fetch": "fetching a ball",
    "swingup": "swinging up",
    "swingup_sparse": "swinging up",
    "balance": "balancing",
    "balance_sparse": "balancing",
    "spin": "spinning",
    "catch": "catching a ball",
    "escape": "escaping",
}


def _tadpole_spec(domain: str, task: str) -> TaskSpec:
    """Returns the spec of a paper Humanoid/Dog variant."""
    return TaskSpec(
        name=f"{domain}-{task}",
        family="tadpole",
        domain=domain,
        task=task,
        prompt=_TADPOLE_PROMPTS[(domain, task)],
        render_size=_HUMANOID_SIZE if domain == "humanoid" else _DOG_SIZE,
        camera=0,
        action_repeat=_DEFAULT_ACTION_REPEAT,
        episode_steps=_TADPOLE_EPISODE_STEPS,
        success_bonus=0.0,
    )


def _metaworld_spec(task: str) -> TaskSpec:
    """Returns the spec of a paper Meta-World task."""
    return TaskSpec(
        name=f"mw-{task}",
        family="metaworld",
        domain="metaworld",
        task=f"{task}-v3",
        prompt=_METAWORLD_PROMPTS[task],
        render_size=_METAWORLD_SIZE,
        camera="corner2",
        action_repeat=_DEFAULT_ACTION_REPEAT,
        episode_steps=_METAWORLD_AGENT_STEPS * _DEFAULT_ACTION_REPEAT,
        success_bonus=_METAWORLD_SUCCESS_BONUS,
        flipped_cameras=_METAWORLD_FLIPPED,
        moved_cameras=_METAWORLD_MOVED,
        noise_range=_METAWORLD_NOISE_RANGES.get(task, _IMAGE_NOISE_RANGE),
    )


#: The paper's tasks, by public name.
TASKS: Mapping[str, TaskSpec] = OrderedDict(
    [(s.name, s) for s in (_tadpole_spec(d, t) for d, t in _TADPOLE_PROMPTS)]
    + [(s.name, s) for s in (_metaworld_spec(t) for t in _METAWORLD_PROMPTS)]
)


def _suite_prompt(domain: str, task: str) -> str:
    """Returns a generic prompt for a plain suite task, e.g. "a cheetah running"."""
    noun = domain.replace("_", " ")
    gerund = _GERUNDS.get(task)
    return f"a {noun} {gerund}" if gerund else f"a {noun} doing the {task.replace('_', ' ')} task"


def _suite_tasks() -> list[tuple[str, str]]:
    """Returns the supported plain dm_control suite (domain, task) pairs."""
    from dm_control import suite

    return [(d, t) for d, t in suite.ALL_TASKS if d not in _UNSUPPORTED_SUITE_DOMAINS]


def list_tasks() -> list[str]:
    """Returns every valid task name: the paper's tasks first, then plain suite tasks."""
    suite_names = [f"{d}-{t}" for d, t in _suite_tasks()]
    return list(TASKS) + sorted(n for n in suite_names if n not in TASKS)


def task_spec(name: str) -> TaskSpec:
    """Returns the spec for a task name; ValueError (listing the valid names) if it is unknown."""
    if name in TASKS:
        return TASKS[name]
    domain, _, task = name.partition("-")
    if (domain, task) in _suite_tasks():
        return TaskSpec(
            name=name,
            family="suite",
            domain=domain,
            task=task,
            prompt=_suite_prompt(domain, task),
            render_size=_SUITE_SIZE,
            camera=0,
            action_repeat=_DEFAULT_ACTION_REPEAT,
            episode_steps=None,
            success_bonus=0.0,
        )
    raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(list_tasks())}")


def check_noise_range(noise_range: Sequence[int]) -> tuple[int, int]:
    """Returns ``noise_range`` as (low, high); ValueError unless 0 <= low < high, both integers."""
    values = tuple(noise_range)
    if len(values) != 2 or not all(
        isinstance(v, int | np.integer) and not isinstance(v, bool) for v in values
    ):
        raise ValueError(f"noise_range must be two integers (low, high), got {noise_range!r}")
    low, high = int(values[0]), int(values[1])
    if not 0 <= low < high:
        raise ValueError(f"noise_range [{low}, {high}) must satisfy 0 <= low < high")
    return low, high


def step_reward(text_reward: float, success: bool | float, bonus: float) -> float:
    """Returns the actor's reward: the dense text reward plus ``bonus`` when the task succeeded."""
    return float(text_reward) + float(bonus) * float(success)
