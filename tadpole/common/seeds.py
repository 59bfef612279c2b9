"""Every seed the project derives, from one function (`derive`).

A derived seed is a 63-bit blake2b hash of a tag and its parts, the same in every process, on
every platform and in every Python (no `hash()`, no global RNG). 63 bits fit int64, uint64 and
JSON numbers alike. The tags keep the kinds apart: a frame's seed never equals an episode's.

Client side (the actors, `tadpole.gym` and the video links): a run `seed` and a `source` (the
actor id, or the sub-env index of a Gymnasium vector env) name one stream of episodes.

- `frame_seed(seed, source, episode, step, view)`: one scored frame's seed (Score's `seeds`):
  its source noise, its VAE sample and, with per-frame noise levels, its t;
- `timestep_seed(seed, source, episode)`: the episode's noise level t (Score's
  `timestep_seeds`), one for every frame of the episode, as the authors' code draws it;
- `video_seed(seed, source, episode)`: the episode's Video-TADPoLe session seed;
- `reset_seed(seed, source, episode)`: the seed the episode's env reset takes (`Episode.seed`),
  so each episode is reproduced by resetting with its own seed;
- `env_seed(seed, source, index)`: what an env (or a random policy) is built with (31 bits).

Server side, inside one video session, from its session seed:

- `latent_seed(session, k)`: frame k's VAE posterior sample;
- `window_seed(session, stop)`: the source noise of the window that ends before frame `stop`,
  and its noise level when the session draws t per window;
- `session_timestep_seed(session)`: the one noise level of every window (the default, "episode").
"""

from __future__ import annotations

import hashlib

import numpy as np

SEED_BITS = 63
"""Bits of a derived seed (below 2**63: int64, uint64 and JSON all hold it)."""

VIDEO_NOISE_LEVELS = ("episode", "window")
"""A video session's draw of t: one per episode (the authors', default) or one per window."""


def derive(tag: str, *parts: object, bits: int = SEED_BITS) -> int:
    """A stable `bits`-bit seed from a tag and its parts (ints or strings)."""
    text = "/".join([tag, *map(str, parts)])
    digest = hashlib.blake2b(text.encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") >> (64 - bits)


# --- client side: a run seed and a source ---------------------------------------------------


def frame_seed(seed: int, source: int | str, episode: int, step: int, view: int = 0) -> int:
    """The seed one scored frame is sent with: fixed by its place in the source's episodes."""
    return derive("frame", seed, source, episode, step, view)


def timestep_seed(seed: int, source: int | str, episode: int) -> int:
    """The seed of an episode's noise level t: every frame of the episode is scored at one t."""
    return derive("timestep", seed, source, episode)


def video_seed(seed: int, source: int | str, episode: int) -> int:
    """The seed of an episode's Video-TADPoLe session (its windows' noise levels and noise)."""
    return derive("video", seed, source, episode)


def reset_seed(seed: int, source: int | str, episode: int) -> int:
    """The seed an episode's env reset takes: resetting with it reproduces the episode."""
    return derive("reset", seed, source, episode, bits=31)


def env_seed(seed: int, source: int | str, index: int) -> int:
    """The seed env (or policy) `index` of a source is built with."""
    return derive("env", seed, source, index, bits=31)


# --- server side: one video session ---------------------------------------------------------


def latent_seed(session: int, k: int) -> int:
    """Seed of frame k's VAE posterior sample in a video session."""
    return derive("latent", session, k)


def latent_seeds(session: int, start: int, stop: int) -> np.ndarray:
    """(stop - start,) uint64 VAE seeds of frames start .. stop - 1 of a session."""
    return np.array([latent_seed(session, k) for k in range(start, stop)], dtype=np.uint64)


def window_seed(session: int, stop: int) -> int:
    """Seed of the window that ends before frame `stop`: its source noise (and its t per window)."""
    return derive("window", session, stop)


def session_timestep_seed(session: int) -> int:
    """The seed of a session's one noise level, shared by all its windows (t per episode)."""
    return derive("session-timestep", session)


def window_timestep_seed(session: int, noise_level: str) -> int | None:
    """The timestep seed every window of a session is scored with: the session's one
    ("episode"), or None ("window": t from the window's own seed)."""
    if noise_level not in VIDEO_NOISE_LEVELS:
        raise ValueError(
            f"noise_level must be one of {', '.join(VIDEO_NOISE_LEVELS)}, got {noise_level!r}"
        )
    return session_timestep_seed(session) if noise_level == "episode" else None
