"""The job's live progress: a bar on a terminal with a width, else one plain line every 15 s.

Steps are the actors' env steps as they take them (the learner counts their Act calls), not
the steps of episodes received, so the bar moves within an episode. Rates are over the last
30 s. Each env step scores one frame per camera view. The line says what the learner is
doing: random seeding, catching up on updates, or training as the steps come.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from tadpole.common.plot import read_metrics

PLAIN_EVERY_S = 15.0


def terminal_columns(stream: TextIO) -> int:
    """The width of the terminal behind `stream`; 0 for no terminal or one with no width
    (CI, some `docker exec -t`), where a bar would print nothing."""
    try:
        if not stream.isatty():
            return 0
        return os.get_terminal_size(stream.fileno()).columns
    except (OSError, ValueError, AttributeError):
        return 0


def _mean(rows: list[dict[str, str]], key: str, last: int = 10) -> float:
    values = [float(r[key]) for r in rows[-last:] if r.get(key) not in (None, "")]
    return sum(values) / len(values) if values else float("nan")


def learner_doing(info: Any) -> str:
    """`seeding 600/1000` | `catch-up updates 618/1000` | `updates 1200`, from LearnerInfo."""
    acted, seed = int(info.acted_steps), int(info.seed_steps)
    updates, target = int(info.updates), int(info.updates_target)
    if acted < seed:
        return f"random seeding {acted}/{seed}"
    if target - updates > 50:  # behind: the catch-up burst after seeding, or a slow learner
        return f"catch-up updates {updates}/{target}"
    return f"updates {updates}"


class Progress:
    """The bar (or the plain lines) of one run; `update(info)` with each LearnerInfo."""

    def __init__(
        self,
        run_dir: Path,
        total: int,
        start_steps: int,
        views: int = 1,
        show: bool = True,
        stream: TextIO | None = None,
    ):
        self.run_dir, self.total, self.views, self.show = run_dir, total, views, show
        self.stream = stream or sys.stderr
        self.samples: list[tuple[float, int]] = [(time.monotonic(), start_steps)]
        self.last_line = 0.0
        self.bar: Any = None
        if show and terminal_columns(self.stream) > 0:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=min(start_steps, total), unit="step",
                            dynamic_ncols=True, file=self.stream)  # fmt: skip

    def update(self, info: Any) -> None:
        now = time.monotonic()
        steps, learner = 0, ""
        if info is not None:
            steps = max(int(info.env_steps), int(info.acted_steps))  # received or not
            learner = " | " + learner_doing(info)
        steps = min(steps, self.total)
        self.samples = [(t, n) for t, n in self.samples if now - t < 30.0] + [(now, steps)]
        (t0, s0), (t1, s1) = self.samples[0], self.samples[-1]
        rate = (s1 - s0) / max(t1 - t0, 1e-6)
        rows = [r for r in read_metrics(self.run_dir) if r["kind"] == "train"]
        text, gt = _mean(rows, "text_return"), _mean(rows, "gt_return")
        status = (
            f"episodes {len(rows)} | env steps/s {rate:.1f} | frames scored/s "
            f"{rate * self.views:.1f} | text reward {text:.2f} | gt return {gt:.1f}{learner}"
        )
        if self.bar is not None:
            self.bar.set_postfix_str(status, refresh=False)
            self.bar.n = steps
            self.bar.refresh()
        elif self.show and now - self.last_line >= PLAIN_EVERY_S:
            self.last_line = now
            print(f"tadpole run: {steps}/{self.total} env steps | {status}", flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
