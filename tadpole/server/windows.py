"""Video-TADPoLe's sliding-window reward (paper Section 3.2), as a pure aggregator.

No model, no gRPC, no device: it says which windows to score, takes each scored window's
per-frame terms, and hands back per-step rewards as they become final.

Indexing: two alignments. A `Window` holds the consecutive frames [start, stop) of what was
added, frame 0 first; which frame belongs to which step is the alignment:

- "reset" (the default; the authors' code): the first frame is the reset frame o_0, then
  o_1, o_2, ...; step t's frame is o_{t+1}, frame t + 1. The first window is o_0 .. o_{n-1},
  so step 0 is covered by the windows that contain o_1 (twice for n = 4, s = 1). o_0 is in
  windows but is no step's frame: an episode of T steps is T + 1 frames.
- "step" (this project's earlier alignment): the first frame is o_1, the frame after step 0;
  frame and step indices coincide and o_0 is not used. An episode of T steps is T frames.

Which windows are scored, in frames. With window size n and stride s (1 <= s <= n), a window
closes every s frames once n frames exist: stops n, n + s, n + 2s, ... A final window is
forced at episode end, stopping at the last frame, unless a window already stops there. So
every frame is covered (a stride above n would leave frames between windows uncovered, hence
the bound). Two cases to know:

- The first frames are covered only by the windows that start at frame 0 or reach back to
  them; a step's reward averages over however many scored windows contain its frame.
- An episode of fewer than n frames is scored as ONE short window of all its frames.

The reward. Step t's reward is the mean, over every scored window that contains its frame, of
the variant's reward at the frame's position in that window (`tadpole.server.reward.
variant_reward`; the paper's is `symlog(w_align * align[pos]) + symlog(w_rec * rec[pos])`).
With n = 1 and s = 1 in the "step" alignment that is per-frame scoring. Finality: a step is
final once no window that could still be scored contains its frame and every issued window
that contains it has been scored. Without a known episode length the episode could end at
any frame, so a step becomes final n - 1 to n + s - 2 frames after its own frame; with a known
length, one window earlier when s > 1.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from tadpole.server.reward import DEFAULT_VARIANT, W_ALIGN, W_REC, RewardVariant, variant_reward

Alignment = Literal["reset", "step"]
"""Which frame is which step (module docstring): "reset" sends o_0 first, "step" does not."""
ALIGNMENTS: tuple[Alignment, ...] = ("reset", "step")
DEFAULT_ALIGNMENT: Alignment = "reset"
"""The authors' alignment."""


@dataclass(frozen=True, order=True)
class Window:
    """The consecutive frames [start, stop) of one episode (frame k follows step k)."""

    start: int
    stop: int

    @property
    def length(self) -> int:
        """Frames in the window."""
        return self.stop - self.start


def check_window_params(n: int, stride: int, episode_length: int | None = None) -> None:
    """Raise ValueError (one line) unless 1 <= stride <= n and episode_length is None or >= 1."""
    if n < 1:
        raise ValueError(f"window size n must be at least 1, got {n}")
    if not 1 <= stride <= n:
        raise ValueError(
            f"stride must be in [1, n={n}] (a larger stride leaves frames unscored), got {stride}"
        )
    if episode_length is not None and episode_length < 1:
        raise ValueError(f"episode_length must be at least 1 (or unknown), got {episode_length}")


class SlidingWindowReward:
    """Per-step rewards from sliding windows of per-frame terms, final as soon as they can be.

    Drive it with `add_frame()` for each frame (it returns the window to score now, if any),
    `end()` at episode end (the forced final window, if any), and `add_terms(window, align,
    rec, rec_negative)` for each scored window, in any order. After any of them,
    `take_final()` returns the (step, reward) pairs that have just become final, in step
    order: a frame's arrival alone can finalise an earlier step (the forced window it rules
    out would have covered it).
    """

    def __init__(
        self,
        n: int,
        stride: int,
        episode_length: int | None = None,
        *,
        w_align: float = W_ALIGN,
        w_rec: float = W_REC,
        variant: RewardVariant = DEFAULT_VARIANT,
        alignment: Alignment = DEFAULT_ALIGNMENT,
        normalization: str = "symlog",
    ):
        check_window_params(n, stride, episode_length)
        if alignment not in ALIGNMENTS:
            raise ValueError(f"alignment must be one of {', '.join(ALIGNMENTS)}, got {alignment!r}")
        self.n = n
        self.stride = stride
        self.episode_length = episode_length
        """Steps in the episode when known (frames: one more in the "reset" alignment)."""
        self.w_align = w_align
        self.w_rec = w_rec
        self.variant: RewardVariant = variant
        self.normalization = normalization
        """The pointwise f of each weighted term (`tadpole.server.reward.normalize_term`)."""
        self.alignment: Alignment = alignment
        self.offset = 1 if alignment == "reset" else 0
        """Frames before step 0's frame (the reset frame o_0, or none)."""
        self._last_frame = None if episode_length is None else episode_length + self.offset
        self.frames = 0
        """Frames added so far."""
        self.ended = False
        self._sums: list[float] = []  # per frame: sum of window rewards at its position
        self._counts: list[int] = []  # per frame: scored windows containing it
        self._waiting: list[int] = []  # per frame: issued, not yet scored windows containing it
        self._pending: set[Window] = set()
        self._stops: set[int] = set()  # stops of every issued window
        self._next_final = 0

    @property
    def _plus(self) -> str:
        return " steps, plus the reset frame" if self.offset else ""

    # -- schedule ----------------------------------------------------------------------------

    def _is_scheduled_stop(self, stop: int) -> bool:
        """Whether the stride schedule closes a window at `stop` (forced ends aside)."""
        return stop >= self.n and (stop - self.n) % self.stride == 0

    def _window_ending_at(self, stop: int) -> Window:
        return Window(max(0, stop - self.n), stop)

    def _issue(self, window: Window) -> Window:
        self._pending.add(window)
        self._stops.add(window.stop)
        for k in range(window.start, window.stop):
            self._waiting[k] += 1
        return window

    def add_frame(self) -> list[Window]:
        """Register the next frame; return the windows due now (none or one)."""
        if self._last_frame is not None and self.frames >= self._last_frame:
            raise ValueError(
                f"the episode has only {self._last_frame} frames (episode_length{self._plus})"
            )
        if self.ended:
            raise ValueError("the episode has ended; no more frames")
        self.frames += 1
        self._sums.append(0.0)
        self._counts.append(0)
        self._waiting.append(0)
        stop = self.frames
        if self._is_scheduled_stop(stop) or stop == self._last_frame:
            if stop == self._last_frame:
                self.ended = True
            return [self._issue(self._window_ending_at(stop))]
        return []

    def end(self) -> list[Window]:
        """End the episode: the forced final window, if due.

        A known episode_length is a promise (steps were made final by it), so ending before it
        is refused; leave the length unknown for episodes that may end early.
        """
        if self.ended:
            return []
        if self._last_frame is not None:
            raise ValueError(
                f"the episode ended after {self.frames} frames but episode_length is "
                f"{self.episode_length}{self._plus}; leave the length unknown if episodes may "
                "end early"
            )
        self.ended = True
        if self.frames == 0 or self.frames in self._stops:
            return []
        return [self._issue(self._window_ending_at(self.frames))]

    def _earliest_future_start(self) -> int:
        """No window issued from now on starts before this frame."""
        if self.ended:
            return self.frames  # nothing more will be issued
        if self._last_frame is None:  # the episode may end right now, or at any later frame
            stop = self.frames if self.frames not in self._stops else self.frames + 1
        else:
            stop = self.frames + 1
            while not (self._is_scheduled_stop(stop) or stop == self._last_frame):
                stop += 1
        return max(0, stop - self.n)

    # -- terms -------------------------------------------------------------------------------

    def add_terms(self, window: Window, align, rec, rec_negative=None) -> None:
        """Record one scored window's per-frame (align, rec[, rec_negative]), each (length,).

        `rec_negative` is needed by the contrastive variant only.
        """
        if window not in self._pending:
            raise ValueError(f"{window} was not issued or was already scored")
        a = torch.as_tensor(np.asarray(align, dtype=np.float64))
        r = torch.as_tensor(np.asarray(rec, dtype=np.float64))
        if a.shape != (window.length,) or r.shape != (window.length,):
            raise ValueError(
                f"{window} needs {window.length} align and rec terms, got "
                f"{tuple(a.shape)} and {tuple(r.shape)}"
            )
        neg = (
            None if rec_negative is None else torch.as_tensor(np.asarray(rec_negative, np.float64))
        )
        rewards = variant_reward(
            self.variant, a, r, neg, w_align=self.w_align, w_rec=self.w_rec,
            normalization=self.normalization,
        ).tolist()  # (length,) by position  # fmt: skip
        self._pending.remove(window)
        for pos, k in enumerate(range(window.start, window.stop)):
            self._sums[k] += rewards[pos]
            self._counts[k] += 1
            self._waiting[k] -= 1

    def take_final(self) -> list[tuple[int, float]]:
        """The (step, reward) pairs released since the last call, in step order.

        A step is released once it and every earlier step are final (windows scored in order,
        as a session does, release each step as soon as it is final).
        """
        limit = self._earliest_future_start()
        out = []
        while (
            self._next_final < limit
            and self._waiting[self._next_final] == 0
            and self._counts[self._next_final] > 0
        ):
            k = self._next_final
            if k >= self.offset:  # the reset frame is no step's frame
                out.append((k - self.offset, self._sums[k] / self._counts[k]))
            self._next_final += 1
        return out

    # -- views -------------------------------------------------------------------------------

    @property
    def steps(self) -> int:
        """Steps whose frames were added so far."""
        return max(0, self.frames - self.offset)

    @property
    def final_steps(self) -> int:
        """Steps 0 .. final_steps - 1 are final."""
        return max(0, self._next_final - self.offset)

    @property
    def done(self) -> bool:
        """The episode has ended and every step is final."""
        return self.ended and self._next_final == self.frames

    @property
    def pending(self) -> list[Window]:
        """Issued windows whose terms have not come in, oldest first."""
        return sorted(self._pending)

    def rewards(self) -> np.ndarray:
        """(steps,) float64: each step's mean over the windows scored so far (NaN if none)."""
        sums = np.asarray(self._sums[self.offset :], dtype=np.float64)
        counts = np.asarray(self._counts[self.offset :], dtype=np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)

    def is_final(self) -> np.ndarray:
        """(steps,) bool: which steps are final."""
        return np.arange(self.steps) < self.final_steps


def window_schedule(num_frames: int, n: int, stride: int) -> list[Window]:
    """Every window scored for an episode of `num_frames` frames, in scoring order (the same
    frame windows in either alignment)."""
    agg = SlidingWindowReward(n, stride, num_frames, alignment="step")
    windows = []
    for _ in range(num_frames):
        windows += agg.add_frame()
    return windows + agg.end()
