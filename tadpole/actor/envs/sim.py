"""The small interface the TADPoLe env drives a simulator through: one control step at a time."""

from __future__ import annotations

from typing import NamedTuple, Protocol

import numpy as np

from tadpole.actor import rendering

rendering.ensure_gl_backend()  # MUJOCO_GL is read when mujoco is first imported

import mujoco  # noqa: E402


class SimStep(NamedTuple):
    """What one simulator control step gives back."""

    obs: np.ndarray  # flat state, float64
    reward: float  # the task's own reward for this step
    ended: bool  # the simulator ended the episode (time limit or termination)
    terminal: bool  # ended by reaching a terminal state (not by a time limit)
    success: float | None  # Meta-World's success flag; None where the task has none


class Sim(Protocol):
    """A simulator the TADPoLe env drives: one control step at a time, actions in [-1, 1]."""

    model: mujoco.MjModel  # for rendering
    data: mujoco.MjData  # for rendering
    action_dim: int  # size of the action vector
    obs_dim: int  # size of the flat state vector
    episode_steps: int  # control steps before the simulator's own time limit
    dt: float  # seconds of simulated time per control step

    def reset(self, seed: int | None) -> np.ndarray:
        """Starts an episode (re-seeding first if ``seed`` is given) and returns the state."""
        ...

    def step(self, action: np.ndarray) -> SimStep:
        """Applies an action in [-1, 1] for one control step."""
        ...

    def close(self) -> None:
        """Frees the simulator."""
        ...
