"""The one scorer interface the actor, the Gymnasium wrappers and the client share.

`FrameScorer` is anything with `score(frames, prompt, seeds, **options) -> RewardResult`:
`tadpole.client.RewardClient` (the reward server, over gRPC) fits, and so does
`InProcessScorer`, which calls a server-side scorer (the mock, a diffusion scorer) in this
process, so gym and actor tests can run with or without a server. Torch-free at import: the
in-process adapter loads the server side only when it is built.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.random  # noqa: F401  (np.random loads lazily, and its first use from several threads at once recurses)

from tadpole.common.wire import as_frame_batch

Seeds = Sequence[int] | np.ndarray | None


@dataclass(frozen=True)
class RewardResult:
    """Per-frame results, each (N,); `rec_negative` only for the contrastive variant, else (0,)."""

    rewards: np.ndarray
    align: np.ndarray
    rec: np.ndarray
    seeds: np.ndarray
    timesteps: np.ndarray
    rec_negative: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))


class FrameScorer(Protocol):
    """Scores (N, H, W, 3) uint8 frames against a prompt, one seed per frame.

    Options (each unset takes the scorer's default): `noise_range`, `w_align`, `w_rec`,
    `noise_samples`, `variant`, `negative_prompt`, `timestep_seeds`, `timeout_s`.
    """

    def score(
        self, frames: np.ndarray, prompt: str, seeds: Seeds = None, **options: Any
    ) -> RewardResult: ...


class InProcessScorer:
    """A server-side `Scorer` (e.g. `tadpole.server.mock.MockScorer`) as a `FrameScorer`:
    the same rewards as a reward server running that scorer, with no server or socket.
    `timeout_s` is accepted and ignored (nothing is remote)."""

    def __init__(self, scorer: Any) -> None:
        from tadpole.server.scorer import ScoreJob  # the server side (torch) loads here

        self.scorer = scorer
        self._job = ScoreJob
        self.calls = 0
        """`score` calls so far (tests count requests with it)."""

    def score(
        self,
        frames: np.ndarray,
        prompt: str,
        seeds: Seeds = None,
        *,
        noise_range: tuple[int, int] | None = None,
        w_align: float | None = None,
        w_rec: float | None = None,
        noise_samples: int = 0,
        variant: str = "",
        negative_prompt: str = "",
        timestep_seeds: Seeds = None,
        timeout_s: float | None = None,
    ) -> RewardResult:
        """Scores the frames here; ValueError for bad input (as the server's INVALID_ARGUMENT)."""
        batch = as_frame_batch(frames)
        if seeds is None:
            seed_array = np.random.default_rng().integers(0, 2**63, batch.shape[0], np.uint64)
        else:
            seed_array = np.asarray([int(s) for s in seeds], np.uint64)
        if seed_array.shape != (batch.shape[0],):
            raise ValueError(f"{len(seed_array)} seeds for {batch.shape[0]} frames")
        options: dict[str, Any] = {}
        if noise_range is not None:
            options["noise_range"] = (int(noise_range[0]), int(noise_range[1]))
        if w_align is not None:
            options["w_align"] = float(w_align)
        if w_rec is not None:
            options["w_rec"] = float(w_rec)
        if noise_samples:
            options["noise_samples"] = int(noise_samples)
        if variant:
            options["variant"] = variant
        if negative_prompt:
            options["negative_prompt"] = negative_prompt
        if timestep_seeds is not None:
            if len(timestep_seeds) != batch.shape[0]:
                n = batch.shape[0]
                raise ValueError(f"{len(timestep_seeds)} timestep seeds for {n} frames")
            options["timestep_seeds"] = np.asarray([int(s) for s in timestep_seeds], np.uint64)
        job = self._job(batch, prompt, seed_array, **options)
        (terms,) = self.scorer.score([job])
        self.calls += 1
        f32 = np.float32
        return RewardResult(
            rewards=np.asarray(terms.reward, f32),
            align=np.asarray(terms.align, f32),
            rec=np.asarray(terms.rec, f32),
            seeds=seed_array,
            timesteps=np.asarray(terms.timesteps, np.int32),
            rec_negative=(
                np.zeros(0, f32)
                if terms.rec_negative is None
                else np.asarray(terms.rec_negative, f32)
            ),
        )
