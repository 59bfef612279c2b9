"""Evaluation rounds (every `eval_freq` env steps, or an actor's own) and their success rates,
one row per round in RUN_DIR/eval.csv.
"""

from __future__ import annotations

import csv
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tadpole.common.episodes import Episode

EVAL_CSV = "eval.csv"


def succeeded(success: np.ndarray, rule: str = "last") -> bool:
    """Whether an episode succeeded: its LAST step's success flag (the authors' rule,
    train_mw.py: `info['success']` of the final step), or with rule "any" any step's."""
    flags = np.asarray(success, np.bool_)
    if not flags.size:
        return False
    return bool(flags[-1]) if rule == "last" else bool(flags.any())


@dataclass
class _Round:
    number: int
    env_steps: int  # when the round was opened
    updates: int
    source: str  # "schedule" (every eval_freq env steps) or the actor id that ran it unasked
    requests_left: int = 0
    episodes: int = 0
    successes: int = 0  # by the last step's flag (the authors' rule)
    successes_any: int = 0  # by any step's flag
    gt_return: float = 0.0
    text_return: float = 0.0


class Evaluations:
    """Evaluation rounds and their success rates, one row per round in RUN_DIR/eval.csv.

    Every `eval_freq` env steps a round opens: the next `eval_episodes` training-episode acks
    ask their actor for an evaluation episode (`request_eval`), and the round closes once
    `eval_episodes` of those arrive (the paper's Meta-World protocol: 30 episodes every 20k
    env steps). Evaluation episodes from an actor nobody asked (an `--eval-only` actor, the
    runner's final evaluation) form that actor's own round of `eval_episodes`. A round still
    open at shutdown is written with the episodes it has: every row says its episode count.
    Evaluation episodes arriving after their round closed are in metrics.csv only.

    An episode is a success when its LAST step succeeded (the authors' rule): `successes` and
    `success_rate`, which the plot and the final line report. `successes_any` and
    `success_any_rate` count an episode with any successful step, for comparison.
    """

    FIELDS = ["round", "source", "env_steps", "updates", "episodes", "successes",
              "success_rate", "successes_any", "success_any_rate", "gt_return", "text_return",
              "time"]  # fmt: skip

    def __init__(self, path: Path, eval_freq: int, eval_episodes: int, env_steps: int):
        if eval_freq < 1 or eval_episodes < 1:
            raise ValueError("eval_freq and eval_episodes must be positive")
        self.path = path
        self.eval_freq, self.eval_episodes = eval_freq, eval_episodes
        self.next_at = (env_steps // eval_freq + 1) * eval_freq
        self._number = self._rows_on_disk()
        self._scheduled: list[_Round] = []  # open, oldest first
        self._asked: dict[str, _Round] = {}  # actor -> the round it was last asked for
        self._unasked: dict[str, _Round] = {}  # actor -> its own open round
        self._lock = threading.Lock()

    def _rows_on_disk(self) -> int:
        if not self.path.exists():
            return 0
        with open(self.path, newline="") as f:
            return sum(1 for _ in csv.DictReader(f))

    def _open(self, source: str, env_steps: int, updates: int) -> _Round:
        return _Round(0, env_steps, updates, source)  # numbered when written

    def after_train_episode(self, actor_id: str, env_steps: int, updates: int) -> bool:
        """Note a training episode's steps; True when its actor should run an evaluation."""
        with self._lock:
            if env_steps >= self.next_at:
                r = self._open("schedule", env_steps, updates)
                r.requests_left = self.eval_episodes
                self._scheduled.append(r)
                while self.next_at <= env_steps:
                    self.next_at += self.eval_freq
            for r in self._scheduled:
                if r.requests_left > 0:
                    r.requests_left -= 1
                    self._asked[actor_id] = r
                    return True
            return False

    def add(self, ep: Episode, env_steps: int, updates: int) -> None:
        """Count an evaluation episode into its round; write the round once it is full."""
        with self._lock:
            r = self._asked.get(ep.actor_id)
            if r is None:
                r = self._unasked.get(ep.actor_id)
                if r is None:
                    r = self._unasked[ep.actor_id] = self._open(ep.actor_id, env_steps, updates)
            elif r.episodes >= self.eval_episodes:
                return  # a late one: its round is written
            r.episodes += 1
            r.successes += int(succeeded(ep.success))
            r.successes_any += int(succeeded(ep.success, "any"))
            r.gt_return += ep.gt_return
            r.text_return += ep.text_return
            if r.episodes >= self.eval_episodes:
                self._write(r)
                if r in self._scheduled:
                    self._scheduled.remove(r)
                if self._unasked.get(ep.actor_id) is r:
                    del self._unasked[ep.actor_id]

    def _write(self, r: _Round) -> None:
        self._number += 1
        r.number = self._number
        new = not self.path.exists()
        with open(self.path, "a", newline="") as f:
            out = csv.DictWriter(f, self.FIELDS)
            if new:
                out.writeheader()
            n = max(r.episodes, 1)
            out.writerow({
                "round": r.number, "source": r.source, "env_steps": r.env_steps,
                "updates": r.updates, "episodes": r.episodes, "successes": r.successes,
                "success_rate": f"{r.successes / n:.4f}", "successes_any": r.successes_any,
                "success_any_rate": f"{r.successes_any / n:.4f}",
                "gt_return": f"{r.gt_return / n:.4f}",
                "text_return": f"{r.text_return / n:.4f}", "time": f"{time.time():.3f}",
            })  # fmt: skip

    def close(self) -> None:
        """Write the rounds still open, with the episodes they got."""
        with self._lock:
            for r in [*self._scheduled, *self._unasked.values()]:
                if r.episodes:
                    self._write(r)
            self._scheduled.clear()
            self._unasked.clear()
