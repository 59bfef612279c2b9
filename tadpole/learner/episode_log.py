"""The learner's durable episode log: append-only, checksummed, fsynced before acknowledging.

Each record is `MAGIC | u32 length | u32 crc32 | payload`, the payload being one episode's
msgpack document (`tadpole.common.episodes.encode_episode`). A record is on disk (flushed and
fsynced) before `append` returns, so an acknowledged episode survives a killed learner.
On open, the log is scanned; the writer (the learner, the only one) cuts a torn last record
(a crash mid-write) off, and any other damage is an error rather than silently lost data.
Readers open it with `readonly=True`: they never change the file, and a record the writer
is still writing looks torn to them, so they stop before it. The replay buffer is rebuilt by
replaying the records in order.
"""

from __future__ import annotations

import logging
import os
import struct
import threading
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from tadpole.common.episodes import Episode, decode_episode, encode_episode

log = logging.getLogger(__name__)

MAGIC = b"TPE1"
_HEADER = struct.Struct("<4sII")  # magic, payload length, crc32 of the payload


class LogCorrupt(RuntimeError):
    """A record in the middle of the log fails its checksum: the log needs a human."""


class EpisodeLog:
    """Episodes keyed by (actor_id, episode), each stored once, in arrival order."""

    def __init__(self, path: str | os.PathLike[str], *, fsync: bool = True, readonly: bool = False):
        self.path = Path(path)
        self.readonly = readonly
        self._fsync = fsync
        self._lock = threading.Lock()
        self._seen: set[tuple[str, int]] = set()
        self.episodes = 0
        self.steps = 0
        self._file: BinaryIO | None = None
        if readonly:
            if not self.path.exists():
                raise FileNotFoundError(f"no episode log at {self.path}")
            self._scan()
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        valid = self._scan()
        self._file = open(self.path, "ab")  # noqa: SIM115 - held open for the log's life
        if self._file.tell() != valid:
            log.warning("episode log %s: cutting a torn record at byte %d", self.path, valid)
            self._file.truncate(valid)
            self._file.seek(valid)

    def _records(self) -> Iterator[tuple[int, bytes]]:
        """(end offset, payload) for each whole record; stops at a torn tail."""
        if not self.path.exists():
            return
        size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            offset = 0
            while offset + _HEADER.size <= size:
                magic, length, crc = _HEADER.unpack(f.read(_HEADER.size))
                end = offset + _HEADER.size + length
                if magic != MAGIC:
                    raise LogCorrupt(f"{self.path}: bad record marker at byte {offset}")
                if end > size:
                    return  # torn tail: the learner died mid-write, before acknowledging
                payload = f.read(length)
                if zlib.crc32(payload) != crc:
                    if end == size:
                        return  # a torn final record
                    raise LogCorrupt(f"{self.path}: checksum mismatch in record at byte {offset}")
                yield end, payload
                offset = end

    def _scan(self) -> int:
        valid = 0
        for end, payload in self._records():
            ep = decode_episode(payload)
            self._note(ep)
            valid = end
        return valid

    def _note(self, ep: Episode) -> None:
        self._seen.add((ep.actor_id, ep.episode))
        self.episodes += 1
        self.steps += ep.steps

    def __contains__(self, key: tuple[str, int]) -> bool:
        return key in self._seen

    def append(self, ep: Episode) -> bool:
        """Store `ep` durably; False (and nothing written) when it is already in the log."""
        with self._lock:
            if self._file is None:
                raise PermissionError(f"episode log {self.path} is open read-only")
            if (ep.actor_id, ep.episode) in self._seen:
                return False
            payload = encode_episode(ep)
            self._file.write(_HEADER.pack(MAGIC, len(payload), zlib.crc32(payload)) + payload)
            self._file.flush()
            if self._fsync:
                os.fsync(self._file.fileno())
            self._note(ep)
            return True

    def __iter__(self) -> Iterator[Episode]:
        """Every stored episode, in arrival order."""
        with self._lock:
            if self._file is not None:
                self._file.flush()
        for _, payload in self._records():
            yield decode_episode(payload)

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.close()
