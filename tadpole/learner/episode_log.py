"""The learner's durable episode log: append-only, checksummed, fsynced before acknowledging.

The log is a file of episode records (`tadpole.common.episodes.encode_record`, the format an
actor's `--output` has too). A record is on disk (written and fsynced) before `append`
returns, so an acknowledged episode survives a killed learner. A write that fails (a full
disk: ENOSPC) is rolled back to the last good record before the error is raised, so nothing
of it stays behind to be written again: the actor's retry stores the episode once.

On open, the log is scanned; the writer (the learner, the only one) cuts a torn last record
(a crash mid-write) off. Readers open it with `readonly=True`: they never change the file, and
a record the writer is still writing looks torn to them, so they stop before it. The replay
buffer is rebuilt by `replay`, which quarantines a record that is damaged or that the learner
refuses (`check`): it copies the record to `quarantine/`, says so in one line and goes on.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

from tadpole.common.episodes import (
    Episode,
    EpisodeError,
    LogCorrupt,
    Record,
    Records,
    encode_record,
)

log = logging.getLogger(__name__)

__all__ = ["EpisodeLog", "LogCorrupt"]


class EpisodeLog:
    """Episodes keyed by (actor_id, episode), each stored once, in arrival order."""

    def __init__(self, path: str | os.PathLike[str], *, fsync: bool = True, readonly: bool = False):
        self.path = Path(path)
        self.readonly = readonly
        self._fsync = fsync
        self._lock = threading.Lock()
        self._seen: set[tuple[str, int]] = set()
        self.records = 0  # whole records, invalid ones included
        self.episodes = 0
        self.steps = 0
        self._fd: int | None = None
        self._end = 0  # the end of the last good record: where the next one goes
        if readonly:
            if not self.path.exists():
                raise FileNotFoundError(f"no episode log at {self.path}")
            self._scan()
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.touch()
        valid = self._scan()
        self._fd = os.open(self.path, os.O_WRONLY)
        if os.fstat(self._fd).st_size != valid:
            log.warning("episode log %s: cutting a torn record at byte %d", self.path, valid)
            os.ftruncate(self._fd, valid)
        self._end = valid

    def _scan(self) -> int:
        """Note every whole record's key; the end of the last whole record."""
        valid = 0
        if not self.path.exists():
            return 0
        for record in Records(self.path):
            self.records += 1
            valid = record.end
            try:
                self._note(record.episode())
            except EpisodeError:
                pass  # quarantined by `replay`
        return valid

    def _note(self, ep: Episode) -> None:
        self._seen.add((ep.actor_id, ep.episode))
        self.episodes += 1
        self.steps += ep.steps

    def __contains__(self, key: tuple[str, int]) -> bool:
        return key in self._seen

    def append(self, ep: Episode) -> bool:
        """Store `ep` durably; False (and nothing written) when it is already in the log.

        OSError (ENOSPC...) when it cannot be written: the log is then as it was before."""
        with self._lock:
            if self._fd is None:
                raise PermissionError(f"episode log {self.path} is open read-only")
            if (ep.actor_id, ep.episode) in self._seen:
                return False
            record = encode_record(ep)
            try:
                written = 0
                while written < len(record):
                    written += os.pwrite(self._fd, record[written:], self._end + written)
                if self._fsync:
                    os.fsync(self._fd)
            except OSError:
                self._roll_back()
                raise
            self._end += len(record)
            self.records += 1
            self._note(ep)
            return True

    def _roll_back(self) -> None:
        """Cut a failed write off at the last good record (truncating frees, so it works on a
        full disk too); if even that fails, the log refuses further appends."""
        assert self._fd is not None
        try:
            os.ftruncate(self._fd, self._end)
        except OSError as e:
            log.error("episode log %s: cannot roll back a failed write: %s", self.path, e)
            os.close(self._fd)
            self._fd = None

    def __iter__(self) -> Iterator[Episode]:
        """Every valid stored episode, in arrival order."""
        for _, ep in self.replay():
            yield ep

    def replay(
        self, check: Callable[[Episode], None] | None = None
    ) -> Iterator[tuple[int, Episode]]:
        """(index, episode) of each stored record in order, indices counting every record.

        A record that is damaged, does not decode, or that `check` refuses (raising
        EpisodeError) is quarantined: copied to `quarantine/` beside the log (once), logged
        in one line, and skipped."""
        for index, record in enumerate(Records(self.path)):
            try:
                ep = record.episode()
                if check is not None:
                    check(ep)
            except EpisodeError as e:
                self._quarantine(record, str(e))
                continue
            yield index, ep

    def _quarantine(self, record: Record, reason: str) -> None:
        """Copy a refused record aside (the writer only; a reader just says so) and log it."""
        folder = self.path.parent / "quarantine"
        target = folder / f"{self.path.name}.{record.offset:012d}"
        if self.readonly:
            log.warning(
                "episode log %s: skipping the record at byte %d (%s)",
                self.path,
                record.offset,
                reason,
            )
            return
        if not target.exists():
            folder.mkdir(exist_ok=True)
            with open(self.path, "rb") as f:
                f.seek(record.offset)
                target.write_bytes(f.read(record.end - record.offset))
        log.warning(
            "episode log %s: record at byte %d quarantined (%s), copy in %s; going on",
            self.path,
            record.offset,
            reason,
            target,
        )

    def close(self) -> None:
        with self._lock:
            if self._fd is not None:
                os.close(self._fd)
                self._fd = None
