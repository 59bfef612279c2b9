"""Moved to `tadpole.common.episodes` (the episode codec actors and the learner share)."""

from tadpole.common.episodes import (
    MAX_EPISODE_BYTES,
    MAX_STEPS,
    SCHEMA_VERSION,
    Episode,
    EpisodeError,
    decode_episode,
    encode_episode,
    validate,
)

__all__ = [
    "MAX_EPISODE_BYTES",
    "MAX_STEPS",
    "SCHEMA_VERSION",
    "Episode",
    "EpisodeError",
    "decode_episode",
    "encode_episode",
    "validate",
]
