"""The empirical reward normalisations (the paper's appendix, "Normalization Study"): min-max
rescaling and standardisation of the direct-scaled reward with running statistics.

    minmax        2 (x - min) / (max - min) - 1     (into [-1, 1] over what was seen)
    standardize   (x - mean) / std

The pointwise ones (symlog, direct, symexp) are in `tadpole.server.reward`, beside the reward
math; these two need a state, which the learner keeps per run and saves with its checkpoints.
numpy only: the learner imports this without the reward server's code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def minmax_rescale(x: np.ndarray, low: float, high: float) -> np.ndarray:
    """2 (x - low) / (high - low) - 1: [low, high] onto [-1, 1]; 0 where high == low."""
    x = np.asarray(x, np.float64)
    span = high - low
    if not span > 0:
        return np.zeros_like(x)
    return 2.0 * (x - low) / span - 1.0


def standardize(x: np.ndarray, mean: float, std: float) -> np.ndarray:
    """(x - mean) / std; x - mean where std is 0 (one value seen)."""
    x = np.asarray(x, np.float64)
    return (x - mean) / std if std > 0 else x - mean


@dataclass
class RewardStats:
    """Running statistics of the direct-scaled reward (count, mean, M2 by Welford, min, max)
    for the empirical normalisations; `state()` / `from_state()` go into a checkpoint."""

    count: int = 0
    mean: float = 0.0
    m2: float = 0.0
    low: float = math.inf
    high: float = -math.inf

    def update(self, x: np.ndarray) -> None:
        """Add values (any shape) to the statistics (Chan et al.'s parallel Welford step)."""
        values = np.asarray(x, np.float64).ravel()
        if not values.size:
            return
        n, mean = values.size, float(values.mean())
        m2 = float(((values - mean) ** 2).sum())
        total = self.count + n
        delta = mean - self.mean
        self.mean += delta * n / total
        self.m2 += m2 + delta**2 * self.count * n / total
        self.count = total
        self.low = min(self.low, float(values.min()))
        self.high = max(self.high, float(values.max()))

    @property
    def std(self) -> float:
        """Population standard deviation of everything seen (0 before two values)."""
        return math.sqrt(self.m2 / self.count) if self.count else 0.0

    def apply(self, x: np.ndarray, normalization: str) -> np.ndarray:
        """x rescaled by "minmax" or "standardize" with the statistics as they are now."""
        if normalization == "minmax":
            return minmax_rescale(x, self.low, self.high)
        if normalization == "standardize":
            return standardize(x, self.mean, self.std)
        raise ValueError(f"RewardStats applies minmax or standardize, not {normalization!r}")

    def state(self) -> dict[str, float]:
        return {"count": self.count, "mean": self.mean, "m2": self.m2,
                "low": self.low, "high": self.high}  # fmt: skip

    @classmethod
    def from_state(cls, state: dict[str, float]) -> RewardStats:
        return cls(int(state["count"]), float(state["mean"]), float(state["m2"]),
                   float(state["low"]), float(state["high"]))  # fmt: skip
