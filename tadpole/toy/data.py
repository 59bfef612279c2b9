"""Cartpole frames of random states, rendered fast at 64 x 64, for training and evaluation.

A state is a cart position and a pole angle; velocities do not show in a still frame. States
are set on the env's own physics and rendered through its reward camera (camera 0, fixed), so
the frames are exactly what `make_env(task).render()` shows during an episode. The empty scene
(the cart moved far out of view) is what `PixelUnshuffleLatents` subtracts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

RESOLUTION = 64
"""Pixels per side of toy frames."""
CART_RANGE = 1.5
"""Cart positions are drawn from [-CART_RANGE, CART_RANGE] (the camera sees about +-1.66)."""
_OUT_OF_VIEW = 100.0  # metres: a cart position no camera sees


@dataclass(frozen=True)
class Frames:
    """Rendered frames and the states they show."""

    frames: np.ndarray
    """(N, H, W, 3) uint8."""
    positions: np.ndarray
    """(N,) cart positions, metres."""
    angles: np.ndarray
    """(N,) pole angles, radians, wrapped to (-pi, pi]; 0 is upright."""

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    def subset(self, mask: np.ndarray) -> Frames:
        """The frames where `mask` (N,) holds (or at the indices it lists)."""
        return Frames(self.frames[mask], self.positions[mask], self.angles[mask])


class StateRenderer:
    """Renders chosen cartpole states through a task's reward camera."""

    def __init__(self, task: str = "cartpole-swingup", size: int = RESOLUTION, seed: int = 0):
        from tadpole.actor.envs import make_env

        if not task.startswith("cartpole-"):
            raise ValueError(f"the toy domain renders cartpole tasks only, got {task!r}")
        self.env = make_env(task, seed=seed, render_size=(size, size), render_quality="fast")
        self.env.reset(seed=seed)
        self.physics: Any = self.env.sim.env.physics  # type: ignore[attr-defined]

    def render(self, position: float, angle: float) -> np.ndarray:
        """(H, W, 3) uint8 frame of the cart at `position` with the pole at `angle`."""
        with self.physics.reset_context():
            self.physics.named.data.qpos["slider"] = position
            self.physics.named.data.qpos["hinge_1"] = angle
            self.physics.data.qvel[:] = 0.0
        return self.env.render()

    def render_many(self, positions: np.ndarray, angles: np.ndarray) -> np.ndarray:
        """(N, H, W, 3) uint8 frames of N states."""
        return np.stack(
            [self.render(float(x), float(a)) for x, a in zip(positions, angles, strict=True)]
        )

    def empty_scene(self) -> np.ndarray:
        """(H, W, 3) uint8 frame with the cart and pole out of view: the background."""
        return self.render(_OUT_OF_VIEW, 0.0)

    def close(self) -> None:
        """Frees the renderer and the simulator."""
        self.env.close()

    def __enter__(self) -> StateRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def random_states(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(positions, angles), each (n,): cart uniform in the visible range, angle uniform."""
    from tadpole.toy.captions import wrap_angle

    positions = rng.uniform(-CART_RANGE, CART_RANGE, n)
    angles = wrap_angle(rng.uniform(-np.pi, np.pi, n))
    return positions, angles


def render_random(
    n: int, seed: int, *, task: str = "cartpole-swingup", renderer: StateRenderer | None = None
) -> Frames:
    """`n` frames of random states drawn from `seed` (the same seed gives the same frames)."""
    rng = np.random.default_rng(seed)
    positions, angles = random_states(n, rng)
    if renderer is not None:
        return Frames(renderer.render_many(positions, angles), positions, angles)
    with StateRenderer(task) as r:
        return Frames(r.render_many(positions, angles), positions, angles)


def render_poses(
    n: int, seed: int, angle_ranges: list[tuple[float, float]], renderer: StateRenderer
) -> Frames:
    """`n` frames per (low, high) |angle| range in radians, random side and cart, from `seed`."""
    from tadpole.toy.captions import wrap_angle

    rng = np.random.default_rng(seed)
    parts = []
    for low, high in angle_ranges:
        positions = rng.uniform(-CART_RANGE, CART_RANGE, n)
        angles = wrap_angle(rng.uniform(low, high, n) * rng.choice([-1.0, 1.0], n))
        parts.append(Frames(renderer.render_many(positions, angles), positions, angles))
    return Frames(
        np.concatenate([p.frames for p in parts]),
        np.concatenate([p.positions for p in parts]),
        np.concatenate([p.angles for p in parts]),
    )
