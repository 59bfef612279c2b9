"""What the processes need to know about a task without building it (no MuJoCo here).

`VIDEO_TASKS`: the paper's Video-TADPoLe tasks (Section 4.3, Table 3), their prompts and
context window n. The paper searched n in {1, 2, 4, 8} and reports the best per task; it
names n = 4 for Dog and does not name Humanoid's, so 4 is used there too (its text: windows of
8 or more did worse). Windows slide by one frame (every window is scored, the paper's dynamic
programming over all windows); the noise level is U(500, 600), the server's video default.

`TASK_SIZES`: (obs_dim, action_dim, episode agent steps at the task's own action repeat) of the
paper's tasks and the CPU demo task, so the learner sizes its networks and replay without
building an env. `tests/test_actor.py` checks every row against the real env. Any other task
takes its sizes from the actors' hello (`tadpole.actor` checks them against LearnerInfo).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class VideoTask:
    """A Video-TADPoLe task of the paper."""

    prompt: str
    window: int  # n: frames per scored window
    stride: int = 1  # frames between windows


VIDEO_TASKS: dict[str, VideoTask] = {
    "humanoid-walk": VideoTask("a person walking", window=4),
    "dog-walk": VideoTask("a dog walking", window=4),
}

DEFAULT_VIDEO_WINDOW = 4
"""n for a task the paper did not run with Video-TADPoLe."""


@dataclass(frozen=True)
class TaskSizes:
    obs_dim: int
    action_dim: int
    episode_steps: int  # agent steps per episode at the task's default action repeat


_HUMANOID, _DOG, _METAWORLD = TaskSizes(67, 21, 150), TaskSizes(223, 38, 150), TaskSizes(39, 4, 200)
_METAWORLD_TASKS = (
    "door-open door-close drawer-open drawer-close window-open window-close coffee-push "
    "button-press soccer peg-insert-side shelf-place lever-pull"
).split()

TASK_SIZES: dict[str, TaskSizes] = {
    **{f"humanoid-{t}": _HUMANOID for t in ("stand", "walk", "run")},
    **{f"dog-{t}": _DOG for t in ("stand", "walk", "trot", "run")},
    **{f"mw-{t}": _METAWORLD for t in _METAWORLD_TASKS},
    "cartpole-swingup": TaskSizes(5, 1, 500),
    "cartpole-balance": TaskSizes(5, 1, 500),
}


def task_sizes(task: str) -> TaskSizes | None:
    """The task's sizes, or None when only a built env (or an actor's hello) can say."""
    return TASK_SIZES.get(task)


def video_task(task: str) -> VideoTask | None:
    """The paper's Video-TADPoLe settings for `task`, or None if it did not run it."""
    return VIDEO_TASKS.get(task)
