"""The learner's one check of an episode against its own config, before anything is written.

The codec (`tadpole.common.episodes.decode_episode`) checks that bytes describe an episode:
keys, types, dtypes, consistent lengths, finite numbers. What only this learner knows is
checked here, in one place (`Learner.put_episode`, the PutEpisode path, and the resume of the
log): the observation and action sizes of its task, its episode length, actions in [-1, 1],
and bounded ids and texts. A refusal is `EpisodeError` with a one-line reason naming the
field and the value; PutEpisode answers it INVALID_ARGUMENT, and nothing is stored.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tadpole.common.episodes import Episode, EpisodeError

MAX_ID_CHARS = 128
"""Longest actor id (and task name) a learner stores."""
MAX_PROMPT_CHARS = 2048
"""Longest prompt an episode may carry."""
MAX_VIEWS = 64
"""Most camera views an episode's per-view rewards may have."""


@dataclass(frozen=True)
class EpisodeCheck:
    """What a learner accepts; calling it raises EpisodeError for an episode it refuses."""

    task: str
    obs_dim: int
    action_dim: int
    episode_steps: int
    """The learner's episode length in agent steps (`--episode-steps`): no episode is longer."""

    def __call__(self, ep: Episode) -> None:
        for name, text, limit in (
            ("actor_id", ep.actor_id, MAX_ID_CHARS),
            ("task", ep.task, MAX_ID_CHARS),
            ("prompt", ep.prompt, MAX_PROMPT_CHARS),
        ):
            if len(text) > limit:
                raise EpisodeError(f"{name} has {len(text)} characters; the limit is {limit}")
        if ep.obs.shape[1] != self.obs_dim or ep.action.shape[1] != self.action_dim:
            raise EpisodeError(
                f"episode has obs_dim {ep.obs.shape[1]} and action_dim {ep.action.shape[1]}; "
                f"this learner's {self.task} has {self.obs_dim} and {self.action_dim}"
            )
        if ep.steps > self.episode_steps:
            raise EpisodeError(
                f"episode has {ep.steps} steps; this learner's episodes have at most "
                f"{self.episode_steps} (its --episode-steps)"
            )
        if not 1 <= ep.view_rewards.shape[1] <= MAX_VIEWS:
            raise EpisodeError(
                f"view_rewards has {ep.view_rewards.shape[1]} views; 1..{MAX_VIEWS} are accepted"
            )
        for name in ("obs", "action", "reward", "text_reward", "gt_reward", "view_rewards"):
            if not np.isfinite(getattr(ep, name)).all():
                raise EpisodeError(f"{name} has non-finite values")
        low, high = float(ep.action.min()), float(ep.action.max())
        if low < -1.0 or high > 1.0:
            bad = high if high > 1.0 else low
            raise EpisodeError(f"action {bad:g} is outside [-1, 1]")
        if not all(np.isfinite(v) for v in ep.extra.values()):
            raise EpisodeError("extra has non-finite values")
