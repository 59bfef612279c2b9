"""Captions of cartpole frames from the pole angle, with a small template vocabulary.

The angle is the hinge angle wrapped to (-pi, pi]: 0 is upright, positive leans to the right
of the fixed camera's frame, +-pi hangs straight down. Five bands of |angle| name the pose;
each band has a few templates, and the side (left or right) fills in where it matters. The
two prompts the tests and the evaluation use, `UP` and `DOWN`, are templates of the end bands.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

Pose = Literal["up", "leaning", "sideways", "low", "down"]

UP = "a pole pointing up"
"""The prompt for an upright pole."""
DOWN = "a pole hanging down"
"""The prompt for a hanging pole."""

BANDS: tuple[tuple[Pose, float], ...] = (
    ("up", 25.0),
    ("leaning", 65.0),
    ("sideways", 115.0),
    ("low", 155.0),
    ("down", 180.0),
)
"""Each pose and the largest |angle| in degrees that it covers (from the previous band's)."""

TEMPLATES: dict[Pose, tuple[str, ...]] = {
    "up": (UP, "an upright pole", "a pole standing straight up", "a balanced pole pointing up"),
    "leaning": ("a pole leaning {side}", "a pole tilted to the {side}"),
    "sideways": ("a pole pointing {side}", "a horizontal pole pointing {side}"),
    "low": ("a pole hanging down to the {side}", "a pole swinging low on the {side}"),
    "down": (DOWN, "a pole pointing down", "a hanging pole", "a pole hanging straight down"),
}

UPRIGHT_COS = math.cos(math.radians(BANDS[0][1]))
"""cos(angle) above which a pole is upright (the "up" band): cos 25 degrees."""


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Angles in radians wrapped to (-pi, pi]."""
    a = np.asarray(angle, dtype=np.float64)
    wrapped = np.remainder(a + np.pi, 2 * np.pi) - np.pi  # [-pi, pi)
    return np.where(wrapped == -np.pi, np.pi, wrapped)


def pose(angle: float) -> Pose:
    """The pose band of one hinge angle (radians)."""
    degrees = abs(math.degrees(float(wrap_angle(angle))))
    for name, limit in BANDS:
        if degrees <= limit:
            return name
    return "down"


def side(angle: float) -> str:
    """Which way the pole points in the frame: "right" for positive wrapped angles."""
    return "right" if float(wrap_angle(angle)) > 0 else "left"


def captions_for(angle: float) -> tuple[str, ...]:
    """Every caption that fits one hinge angle."""
    s = side(angle)
    return tuple(t.format(side=s) for t in TEMPLATES[pose(angle)])


def caption(angle: float, rng: np.random.Generator) -> str:
    """One caption for a hinge angle, its template drawn from `rng`."""
    options = captions_for(angle)
    return options[int(rng.integers(len(options)))]


def vocabulary() -> list[str]:
    """Every caption any angle can get, in a fixed order."""
    out: list[str] = []
    for name, _ in BANDS:
        for template in TEMPLATES[name]:
            for s in ("left", "right"):
                text = template.format(side=s)
                if text not in out:
                    out.append(text)
    return out
