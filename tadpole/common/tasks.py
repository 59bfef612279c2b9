"""What the processes need to know about a task without building it (no MuJoCo here).

`VIDEO_TASKS`: the paper's Video-TADPoLe tasks (Section 4.3, Table 3), their prompts and
context window n. The paper searched n in {1, 2, 4, 8} and reports the best per task; it
names n = 4 for Dog and does not name Humanoid's, so 4 is used there too (its text: windows of
8 or more did worse). Windows slide by one frame (every window is scored, the paper's dynamic
programming over all windows); the noise level is U(500, 600), the server's video default.

`TASK_SIZES`: (obs_dim, action_dim, episode agent steps at the task's own action repeat) of the
paper's tasks and the dm_control suite tasks, so the learner sizes its networks and replay
without building an env (no MuJoCo in the learner). `tests/test_layout.py` checks every row
against the real env. A task outside the table (none today that builds) makes the learner
build the env once for its sizes.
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
    # The plain dm_control suite tasks `tadpole.actor.envs.list_tasks` offers (measured).
    "acrobot-swingup": TaskSizes(6, 1, 500),
    "acrobot-swingup_sparse": TaskSizes(6, 1, 500),
    "ball_in_cup-catch": TaskSizes(8, 2, 500),
    "cartpole-balance_sparse": TaskSizes(5, 1, 500),
    "cartpole-swingup_sparse": TaskSizes(5, 1, 500),
    "cartpole-three_poles": TaskSizes(11, 1, 500),
    "cartpole-two_poles": TaskSizes(8, 1, 500),
    "cheetah-run": TaskSizes(17, 6, 500),
    "dog-fetch": TaskSizes(232, 38, 500),
    "finger-spin": TaskSizes(9, 2, 500),
    "finger-turn_easy": TaskSizes(12, 2, 500),
    "finger-turn_hard": TaskSizes(12, 2, 500),
    "fish-swim": TaskSizes(24, 5, 500),
    "fish-upright": TaskSizes(21, 5, 500),
    "hopper-hop": TaskSizes(15, 4, 500),
    "hopper-stand": TaskSizes(15, 4, 500),
    "humanoid-run_pure_state": TaskSizes(55, 21, 500),
    "humanoid_CMU-run": TaskSizes(137, 56, 500),
    "humanoid_CMU-stand": TaskSizes(137, 56, 500),
    "humanoid_CMU-walk": TaskSizes(137, 56, 500),
    "manipulator-bring_ball": TaskSizes(44, 5, 500),
    "manipulator-bring_peg": TaskSizes(44, 5, 500),
    "manipulator-insert_ball": TaskSizes(44, 5, 500),
    "manipulator-insert_peg": TaskSizes(44, 5, 500),
    "pendulum-swingup": TaskSizes(3, 1, 500),
    "point_mass-easy": TaskSizes(4, 2, 500),
    "point_mass-hard": TaskSizes(4, 2, 500),
    "reacher-easy": TaskSizes(6, 2, 500),
    "reacher-hard": TaskSizes(6, 2, 500),
    "stacker-stack_2": TaskSizes(49, 5, 500),
    "stacker-stack_4": TaskSizes(63, 5, 500),
    "swimmer-swimmer15": TaskSizes(61, 14, 500),
    "swimmer-swimmer6": TaskSizes(25, 5, 500),
    "walker-run": TaskSizes(24, 6, 500),
    "walker-stand": TaskSizes(24, 6, 500),
    "walker-walk": TaskSizes(24, 6, 500),
}


def task_sizes(task: str) -> TaskSizes | None:
    """The task's sizes, or None when only a built env (or an actor's hello) can say."""
    return TASK_SIZES.get(task)


def video_task(task: str) -> VideoTask | None:
    """The paper's Video-TADPoLe settings for `task`, or None if it did not run it."""
    return VIDEO_TASKS.get(task)


def reports_success(task: str) -> bool:
    """Whether the task's env reports success (Meta-World does; dm_control tasks do not)."""
    return task.startswith("mw-")
