"""Episodes as the actor ships them and the learner stores them: a strict msgpack codec.

An episode of T agent steps holds T+1 states (the last is the state after the final action)
and T of everything else. On the wire and in the learner's log it is one msgpack map whose
arrays are raw little-endian bytes with a dtype name and a shape. Decoding checks every key,
type, dtype, shape and size against the schema below and never builds arbitrary objects:
bytes that do not describe a valid episode raise `EpisodeError` with a one-line reason.

On disk, episodes are records, `MAGIC | u32 length | u32 crc32 | payload` (the payload one
episode document), in one format for the learner's log and the actor's `--output` file alike:
`encode_record` writes one, `scan_records` walks a file's records and `read_episodes` is the
one reader of either file.

numpy and msgpack only, so actors and clients install light.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

SCHEMA_VERSION = 1
MAX_EPISODE_BYTES = 64 * 2**20  # a decoded episode larger than this is refused
MAX_STEPS = 100_000

_DTYPES = {"float32": np.float32, "bool": np.bool_}


class EpisodeError(ValueError):
    """Bytes that are not a valid episode document; the message is one line."""


@dataclass(frozen=True)
class Episode:
    """One complete episode from one env of one actor.

    `(actor_id, episode)` names it for good: the learner stores each pair once.
    """

    actor_id: str
    episode: int  # per-actor sequence number, from 0
    task: str
    prompt: str
    obs: np.ndarray  # (T+1, obs_dim) float32: states before each action, plus the last
    action: np.ndarray  # (T, action_dim) float32, in [-1, 1]
    reward: np.ndarray  # (T,) float32: the reward the learner trains on (text + success bonus)
    text_reward: np.ndarray  # (T,) float32: the reward server's reward (mean over views)
    gt_reward: np.ndarray  # (T,) float32: the task's own reward
    success: np.ndarray  # (T,) bool
    view_rewards: np.ndarray  # (T, V) float32: per-camera text rewards (V = 1 for one view)
    eval: bool = False  # an evaluation episode (deterministic actions)
    seed: int = 0  # the env seed of this episode
    env_index: int = 0  # which of the actor's envs produced it
    extra: dict[str, float] = field(default_factory=dict)  # scalar metadata, e.g. timings

    def __post_init__(self) -> None:
        validate(self)

    @property
    def steps(self) -> int:
        return int(self.action.shape[0])

    @property
    def gt_return(self) -> float:
        return float(self.gt_reward.sum(dtype=np.float64))

    @property
    def text_return(self) -> float:
        return float(self.text_reward.sum(dtype=np.float64))


_ARRAYS: dict[str, tuple[str, int]] = {  # name -> (dtype, ndim)
    "obs": ("float32", 2),
    "action": ("float32", 2),
    "reward": ("float32", 1),
    "text_reward": ("float32", 1),
    "gt_reward": ("float32", 1),
    "success": ("bool", 1),
    "view_rewards": ("float32", 2),
}
_SCALARS: dict[str, type | tuple[type, ...]] = {
    "actor_id": str,
    "episode": int,
    "task": str,
    "prompt": str,
    "eval": bool,
    "seed": int,
    "env_index": int,
}


def validate(ep: Episode) -> None:
    """Raise EpisodeError unless fields have the schema's types, dtypes, shapes and values."""
    for name, typ in _SCALARS.items():
        v = getattr(ep, name)
        if not isinstance(v, typ) or (typ is int and isinstance(v, bool)):
            got = type(v).__name__
            raise EpisodeError(f"{name} must be {getattr(typ, '__name__', typ)}, got {got}")
    for name, (dtype, ndim) in _ARRAYS.items():
        a = getattr(ep, name)
        if not isinstance(a, np.ndarray) or a.dtype != _DTYPES[dtype] or a.ndim != ndim:
            got = f"{a.dtype}{list(a.shape)}" if isinstance(a, np.ndarray) else type(a).__name__
            raise EpisodeError(f"{name} must be a {ndim}-d {dtype} array, got {got}")
    t = ep.action.shape[0]
    if not 1 <= t <= MAX_STEPS:
        raise EpisodeError(f"an episode has 1..{MAX_STEPS} steps, got {t}")
    if ep.obs.shape[0] != t + 1:
        raise EpisodeError(
            f"obs must have T+1 = {t + 1} rows for {t} actions, got {ep.obs.shape[0]}"
        )
    for name in ("reward", "text_reward", "gt_reward", "success", "view_rewards"):
        if getattr(ep, name).shape[0] != t:
            raise EpisodeError(f"{name} must have {t} rows, got {getattr(ep, name).shape[0]}")
    if ep.episode < 0 or not ep.actor_id:
        raise EpisodeError("an episode needs a non-empty actor_id and a non-negative number")
    for name in ("obs", "action", "reward", "text_reward", "gt_reward", "view_rewards"):
        if not np.isfinite(getattr(ep, name)).all():
            raise EpisodeError(f"{name} has non-finite values")


def _pack_array(a: np.ndarray) -> dict[str, Any]:
    a = np.ascontiguousarray(a)
    return {
        "dtype": a.dtype.name,
        "shape": list(a.shape),
        "data": a.astype(a.dtype.newbyteorder("<")).tobytes(),
    }


def _unpack_array(name: str, doc: Any) -> np.ndarray:
    dtype, ndim = _ARRAYS[name]
    if not isinstance(doc, dict) or set(doc) != {"dtype", "shape", "data"}:
        raise EpisodeError(f"{name}: expected a map with dtype, shape and data")
    if doc["dtype"] != dtype:
        raise EpisodeError(f"{name}: dtype must be {dtype}, got {doc['dtype']!r}")
    shape = doc["shape"]
    if (
        not isinstance(shape, list)
        or len(shape) != ndim
        or not all(isinstance(d, int) and 0 <= d <= MAX_STEPS * 16 for d in shape)
    ):
        raise EpisodeError(f"{name}: shape must be {ndim} non-negative ints, got {shape!r}")
    data = doc["data"]
    np_dtype = np.dtype(_DTYPES[dtype]).newbyteorder("<")
    if not isinstance(data, bytes) or len(data) != int(np.prod(shape)) * np_dtype.itemsize:
        raise EpisodeError(f"{name}: data length does not match shape {shape} of {dtype}")
    if dtype == "bool" and data and np.frombuffer(data, np.uint8).max() > 1:
        raise EpisodeError(f"{name}: bool bytes must be 0 or 1")
    return np.frombuffer(data, dtype=np_dtype).astype(_DTYPES[dtype]).reshape(shape)


def encode_episode(ep: Episode) -> bytes:
    """Episode -> one msgpack document (what `Episode.payload` and the learner's log hold)."""
    doc: dict[str, Any] = {"v": SCHEMA_VERSION}
    doc.update({k: getattr(ep, k) for k in _SCALARS})
    doc.update({k: _pack_array(getattr(ep, k)) for k in _ARRAYS})
    doc["extra"] = {str(k): float(v) for k, v in ep.extra.items()}
    return msgpack.packb(doc, use_bin_type=True)


def decode_episode(data: bytes, *, max_bytes: int = MAX_EPISODE_BYTES) -> Episode:
    """msgpack bytes -> Episode, or EpisodeError saying what is wrong. Safe on untrusted input."""
    if len(data) > max_bytes:
        raise EpisodeError(f"episode of {len(data)} bytes exceeds the {max_bytes}-byte limit")
    try:
        doc = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            max_str_len=1 << 16,
            max_bin_len=max_bytes,
            max_array_len=16,
            max_map_len=64,
            max_ext_len=0,
        )
    except Exception as e:  # msgpack raises several types for malformed input
        raise EpisodeError(f"not a msgpack episode document: {type(e).__name__}: {e}") from None
    if not isinstance(doc, dict):
        raise EpisodeError("an episode document must be a msgpack map")
    if doc.get("v") != SCHEMA_VERSION:
        raise EpisodeError(f"unsupported episode schema version {doc.get('v')!r}")
    expected = {"v", "extra", *_SCALARS, *_ARRAYS}
    if set(doc) != expected:
        missing, unknown = sorted(expected - set(doc)), sorted(set(doc) - expected)
        raise EpisodeError(f"episode keys: missing {missing}, unknown {unknown}")
    values: dict[str, Any] = {}
    for k, typ in _SCALARS.items():
        v = doc[k]
        if not isinstance(v, typ) or (typ is int and isinstance(v, bool)):
            raise EpisodeError(
                f"{k} must be {getattr(typ, '__name__', typ)}, got {type(v).__name__}"
            )
        values[k] = v
    for k in _ARRAYS:
        values[k] = _unpack_array(k, doc[k])
    extra = doc["extra"]
    if not isinstance(extra, dict) or not all(
        isinstance(k, str) and isinstance(v, float) for k, v in extra.items()
    ):
        raise EpisodeError("extra must map strings to floats")
    return Episode(**values, extra=extra)


# --- records on disk ------------------------------------------------------------------------

MAGIC = b"TPE1"
RECORD_HEADER = struct.Struct("<4sII")  # magic, payload length, crc32 of the payload


class LogCorrupt(EpisodeError):
    """A file of records whose framing is broken in the middle (no record boundary to resume
    at): it needs a human."""


def encode_record(ep: Episode) -> bytes:
    """One episode as a checksummed record (what the learner's log and `--output` hold)."""
    payload = encode_episode(ep)
    return RECORD_HEADER.pack(MAGIC, len(payload), zlib.crc32(payload)) + payload


@dataclass(frozen=True)
class Record:
    """One whole record of a file: its byte range and payload; `damaged` when its checksum
    fails (the payload is then not to be trusted)."""

    offset: int
    end: int
    payload: bytes
    damaged: bool = False

    def episode(self) -> Episode:
        """The record's episode, or EpisodeError (damaged, or not a valid document)."""
        if self.damaged:
            raise EpisodeError(f"record at byte {self.offset} fails its checksum")
        return decode_episode(self.payload)


class Records:
    """The whole records of a file, in order (`iter`); `torn_at` is the offset of a torn tail
    (a record cut short: a crash mid-write, or the writer is still writing it), once read.

    A record whose checksum fails but whose length leads to another record (or to the end of
    the file) is yielded `damaged`, and reading goes on; a bad record marker raises LogCorrupt.
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)
        self.torn_at: int | None = None

    def __iter__(self) -> Iterator[Record]:
        self.torn_at = None
        size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            offset = 0
            while offset < size:
                if offset + RECORD_HEADER.size > size:
                    self.torn_at = offset
                    return
                f.seek(offset)
                magic, length, crc = RECORD_HEADER.unpack(f.read(RECORD_HEADER.size))
                if magic != MAGIC:
                    raise LogCorrupt(f"{self.path}: bad record marker at byte {offset}")
                end = offset + RECORD_HEADER.size + length
                if end > size:
                    self.torn_at = offset
                    return
                payload = f.read(length)
                if zlib.crc32(payload) != crc:
                    if end == size:  # a torn final record (its bytes not all written)
                        self.torn_at = offset
                        return
                    f.seek(end)
                    if f.read(len(MAGIC)) != MAGIC:
                        raise LogCorrupt(
                            f"{self.path}: checksum mismatch in record at byte {offset}, "
                            "and no record follows it"
                        )
                    yield Record(offset, end, payload, damaged=True)
                else:
                    yield Record(offset, end, payload)
                offset = end


def read_episodes(path: str | os.PathLike[str], *, torn_ok: bool = False) -> Iterator[Episode]:
    """The episodes of a record file (the learner's log or an actor's `--output`), in order.

    EpisodeError names a record that is damaged or invalid, and a torn tail unless `torn_ok`
    (a reader of a file still being written stops before it)."""
    records = Records(path)
    for index, record in enumerate(records):
        try:
            yield record.episode()
        except EpisodeError as e:
            raise EpisodeError(f"{path}: record {index}: {e}") from None
    if records.torn_at is not None and not torn_ok:
        raise EpisodeError(
            f"{path}: the record at byte {records.torn_at} is cut short (a torn write?)"
        )
