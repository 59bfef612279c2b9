"""The learner's rates (env steps/s, updates/s) and its metrics: one metrics.csv row per
received episode, mirrored to TensorBoard.
"""

from __future__ import annotations

import csv
import logging
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from tadpole.common.episodes import Episode
from tadpole.learner.evaluations import succeeded

if TYPE_CHECKING:
    from tadpole.learner.core import Learner

log = logging.getLogger(__name__)

METRICS_CSV = "metrics.csv"


class _Rate:
    """Env steps/s over the last minute (steps counted when the actors take them) and
    updates/s over the last 10 s."""

    def __init__(self, window_s: float = 60.0):
        self.window_s = window_s
        self.start = time.monotonic()
        self._lock = threading.Lock()  # Act's batcher thread adds, the metrics writer reads
        self._steps: list[tuple[float, int]] = []
        self._updates: list[float] = []

    def add(self, steps: int) -> None:
        with self._lock:
            self._steps.append((time.monotonic(), steps))

    def update(self) -> None:
        self._updates.append(time.monotonic())
        if len(self._updates) > 4096:
            del self._updates[:2048]

    def steps_per_s(self) -> float:
        """Steps in the window over the window's length (shorter only while the learner is
        younger than the window; never under a second)."""
        now = time.monotonic()
        with self._lock:
            self._steps = [(t, n) for t, n in self._steps if now - t < self.window_s]
            steps = sum(n for _, n in self._steps)
        return steps / max(min(self.window_s, now - self.start), 1.0)

    def updates_per_s(self) -> float:
        now = time.monotonic()
        recent = [t for t in self._updates if now - t < 10.0]
        if len(recent) < 2:
            return 0.0
        return (len(recent) - 1) / max(recent[-1] - recent[0], 1e-6)


class _MetricsWriter:
    """One CSV row per received episode (train and eval), mirrored to TensorBoard."""

    FIELDS = [
        "time", "kind", "actor_id", "episode", "env_steps", "updates", "steps",
        "text_return", "gt_return", "success", "success_any", "env_steps_per_s", "updates_per_s",
        "consistency_loss", "reward_loss", "value_loss", "pi_loss", "total_loss",
    ]  # fmt: skip

    def __init__(self, run_dir: Path, tensorboard: bool):
        path = run_dir / METRICS_CSV
        new = not path.exists()
        self._file = open(path, "a", newline="")  # noqa: SIM115
        self._csv = csv.DictWriter(self._file, self.FIELDS, extrasaction="ignore")
        if new:
            self._csv.writeheader()
        self._lock = threading.Lock()
        self._tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(str(run_dir / "tensorboard"))
            except ImportError:  # tensorboard is optional
                log.warning("tensorboard is not installed; metrics go to %s only", path)

    def episode(self, learner: Learner, ep: Episode) -> None:
        status = learner.status()
        row = {
            "time": f"{time.time():.3f}",
            "kind": "eval" if ep.eval else "train",
            "actor_id": ep.actor_id,
            "episode": ep.episode,
            "steps": ep.steps,
            "text_return": ep.text_return,
            "gt_return": ep.gt_return,
            "success": float(succeeded(ep.success)),
            "success_any": float(succeeded(ep.success, "any")),
            **status,
        }
        with self._lock:
            self._csv.writerow(row)
            self._file.flush()
            if self._tb is not None:
                kind = row["kind"]
                step = int(status["env_steps"])
                for key in ("text_return", "gt_return", "success"):
                    self._tb.add_scalar(f"{kind}/{key}", float(row[key]), step)
                for key, value in status.items():
                    if key not in ("env_steps", "episodes"):
                        self._tb.add_scalar(f"train/{key}", float(value), step)

    def close(self) -> None:
        with self._lock:
            self._file.close()
            if self._tb is not None:
                self._tb.close()
