"""Video-TADPoLe's sliding-window reward (paper Section 3.2), as a pure aggregator.

No model, no gRPC, no device: it says which windows to score, takes each scored window's
per-frame terms, and hands back per-step rewards as they become final.

Indexing. The k-th frame of an episode (k = 0, 1, ...) is o_{k+1}, the frame rendered after
step k, so frame and step indices coincide. The reset frame o_0 is not used. A `Window` holds
the consecutive frames [start, stop).

Which windows are scored. With window size n and stride s (1 <= s <= n), a window closes
every s frames once n frames exist: stops n, n + s, n + 2s, ... A final window is forced at
episode end, stopping at the last frame T, unless a window already stops there. So every
frame is covered (a stride above n would leave frames between windows uncovered, hence the
bound). Two cases to know:

- The first n - 1 frames are covered only by the windows that start at frame 0 or reach
  back to them; a step's reward averages over however many scored windows contain it (one
  for step 0), not over n.
- An episode shorter than n (T < n) is scored as ONE short window of all its T frames.

The reward. Step t's reward is the mean, over every scored window that contains frame t,
of `symlog(w_align * align[pos]) + symlog(w_rec * rec[pos])` at the frame's position pos
in that window (`tadpole.server.reward.combine`). With n = 1 and s = 1 that is per-frame
scoring. Finality: a step is final once no window that could still be scored contains it
and every issued window that contains it has been scored. Without a known episode length
the episode could end at any frame, so a step becomes final n - 1 to n + s - 2 frames after
its own frame; with a known length, one window earlier when s > 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from tadpole.server.reward import W_ALIGN, W_REC, combine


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
    rec)` for each scored window, in any order. After any of them, `take_final()` returns the
    (step, reward) pairs that have just become final, in step order: a frame's arrival alone
    can finalise an earlier step (the forced window it rules out would have covered it).
    """

    def __init__(
        self,
        n: int,
        stride: int,
        episode_length: int | None = None,
        *,
        w_align: float = W_ALIGN,
        w_rec: float = W_REC,
    ):
        check_window_params(n, stride, episode_length)
        self.n = n
        self.stride = stride
        self.episode_length = episode_length
        self.w_align = w_align
        self.w_rec = w_rec
        self.frames = 0
        """Frames added so far."""
        self.ended = False
        self._sums: list[float] = []  # per frame: sum of window rewards at its position
        self._counts: list[int] = []  # per frame: scored windows containing it
        self._waiting: list[int] = []  # per frame: issued, not yet scored windows containing it
        self._pending: set[Window] = set()
        self._stops: set[int] = set()  # stops of every issued window
        self._next_final = 0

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
        if self.episode_length is not None and self.frames >= self.episode_length:
            raise ValueError(f"the episode has only {self.episode_length} frames (episode_length)")
        if self.ended:
            raise ValueError("the episode has ended; no more frames")
        self.frames += 1
        self._sums.append(0.0)
        self._counts.append(0)
        self._waiting.append(0)
        stop = self.frames
        if self._is_scheduled_stop(stop) or stop == self.episode_length:
            if stop == self.episode_length:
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
        if self.episode_length is not None:
            raise ValueError(
                f"the episode ended after {self.frames} frames but episode_length is "
                f"{self.episode_length}; leave the length unknown if episodes may end early"
            )
        self.ended = True
        if self.frames == 0 or self.frames in self._stops:
            return []
        return [self._issue(self._window_ending_at(self.frames))]

    def _earliest_future_start(self) -> int:
        """No window issued from now on starts before this frame."""
        if self.ended:
            return self.frames  # nothing more will be issued
        if self.episode_length is None:  # the episode may end right now, or at any later frame
            stop = self.frames if self.frames not in self._stops else self.frames + 1
        else:
            stop = self.frames + 1
            while not (self._is_scheduled_stop(stop) or stop == self.episode_length):
                stop += 1
        return max(0, stop - self.n)

    # -- terms -------------------------------------------------------------------------------

    def add_terms(self, window: Window, align, rec) -> None:
        """Record one scored window's per-frame (align, rec), each (window.length,)."""
        if window not in self._pending:
            raise ValueError(f"{window} was not issued or was already scored")
        a = torch.as_tensor(np.asarray(align, dtype=np.float64))
        r = torch.as_tensor(np.asarray(rec, dtype=np.float64))
        if a.shape != (window.length,) or r.shape != (window.length,):
            raise ValueError(
                f"{window} needs {window.length} align and rec terms, got "
                f"{tuple(a.shape)} and {tuple(r.shape)}"
            )
        rewards = combine(a, r, self.w_align, self.w_rec).tolist()  # (length,) by position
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
            out.append((k, self._sums[k] / self._counts[k]))
            self._next_final += 1
        return out

    # -- views -------------------------------------------------------------------------------

    @property
    def final_steps(self) -> int:
        """Steps 0 .. final_steps - 1 are final."""
        return self._next_final

    @property
    def done(self) -> bool:
        """The episode has ended and every step is final."""
        return self.ended and self._next_final == self.frames

    @property
    def pending(self) -> list[Window]:
        """Issued windows whose terms have not come in, oldest first."""
        return sorted(self._pending)

    def rewards(self) -> np.ndarray:
        """(frames,) float64: each step's mean over the windows scored so far (NaN if none)."""
        sums = np.asarray(self._sums, dtype=np.float64)
        counts = np.asarray(self._counts, dtype=np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)

    def is_final(self) -> np.ndarray:
        """(frames,) bool: which steps are final."""
        return np.arange(self.frames) < self._next_final


def window_schedule(num_frames: int, n: int, stride: int) -> list[Window]:
    """Every window scored for an episode of `num_frames` frames, in scoring order."""
    agg = SlidingWindowReward(n, stride, num_frames)
    windows = []
    for _ in range(num_frames):
        windows += agg.add_frame()
    return windows + agg.end()
