"""Hand-made cartpole policies with a known order of merit, for ranking a reward.

Each maps the cartpole observation [x, cos(angle), sin(angle), x_dot, angle_dot] (angle 0
upright, positive leaning right) to an action in [-1, 1]. On cartpole-swingup their true order,
by the task's own return, is still < random < swinging < spinning < balancing:

- still: no force; the pole hangs.
- random: uniform actions; the pole jiggles near the bottom.
- swinging: pumps energy up to a swing of 60 degrees either side, never near the top.
- spinning: pumps energy past the top, so the pole keeps going round.
- balancing: swings up by energy pumping, then holds the pole upright with a linear law.

The energy of the pole about its pivot, per unit of inertia, is E = w^2 / 2 + c (cos a - 1)
with c = 3 g / (2 l): 0 at rest upright, -2c hanging. Pushing the cart changes it at a rate
proportional to -force * w * cos a, which is what the pumping laws use.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

Policy = Callable[[np.ndarray], float]

GRAVITY_TERM = 3 * 9.81 / 2  # c = 3 g / (2 l) for the suite's 1 m pole
POLICIES = ("still", "random", "swinging", "spinning", "balancing")
"""Every policy, in their true order of merit on cartpole-swingup (worst first)."""


def _state(obs: np.ndarray) -> tuple[float, float, float, float, float]:
    """(x, angle, cos, x_dot, angle_dot) from the flat observation."""
    x, cos, sin, x_dot, w = (float(v) for v in obs[:5])
    return x, float(np.arctan2(sin, cos)), cos, x_dot, w


def energy(cos: float, w: float) -> float:
    """The pole's energy per unit inertia; 0 upright at rest."""
    return 0.5 * w * w + GRAVITY_TERM * (cos - 1.0)


def pump(obs: np.ndarray, target: float, gain: float = 0.5) -> float:
    """Drive the pole's energy towards `target`, keeping the cart near the middle."""
    x, _, cos, x_dot, w = _state(obs)
    e = energy(cos, w)
    push = -gain * (target - e) * w * cos
    if abs(w) < 1e-3 and e < target:  # at rest: a kick to start swinging
        push = 1.0
    return float(np.clip(push - 0.3 * x - 0.2 * x_dot, -1.0, 1.0))


def balance(obs: np.ndarray) -> float:
    """A linear stabilising law near the top: push the cart under the pole."""
    x, angle, _, x_dot, w = _state(obs)
    return float(np.clip(8.0 * angle + 1.6 * w + 0.25 * x + 0.5 * x_dot, -1.0, 1.0))


def make_policy(name: str, seed: int = 0) -> Policy:
    """The policy called `name` (one of POLICIES); `random` draws from `seed`."""
    if name == "still":
        return lambda obs: 0.0
    if name == "random":
        rng = np.random.default_rng(seed)
        return lambda obs: float(rng.uniform(-1.0, 1.0))
    if name == "swinging":
        return lambda obs: pump(obs, target=-1.5 * GRAVITY_TERM)  # swings to 60 degrees up
    if name == "spinning":
        return lambda obs: pump(obs, target=2.0 * GRAVITY_TERM)  # enough to pass the top
    if name == "balancing":

        def swing_up_and_balance(obs: np.ndarray) -> float:
            _, angle, cos, _, w = _state(obs)
            near_top = cos > np.cos(0.5) and abs(w) < 4.0
            return balance(obs) if near_top else pump(obs, target=0.0)

        return swing_up_and_balance
    raise ValueError(f"unknown policy {name!r}; expected one of {', '.join(POLICIES)}")
