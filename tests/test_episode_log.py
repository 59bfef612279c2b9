"""The learner's episode log: durable, deduplicated, and honest about damage."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from tadpole.common.episodes import Episode
from tadpole.learner.episode_log import EpisodeLog, LogCorrupt


def episode(actor: str, number: int, steps: int = 7, obs_dim: int = 5) -> Episode:
    rng = np.random.default_rng(number)
    return Episode(
        actor_id=actor,
        episode=number,
        task="cartpole-swingup",
        prompt="a pole pointing up",
        obs=rng.standard_normal((steps + 1, obs_dim)).astype(np.float32),
        action=rng.uniform(-1, 1, (steps, 1)).astype(np.float32),
        reward=rng.standard_normal(steps).astype(np.float32),
        text_reward=rng.standard_normal(steps).astype(np.float32),
        gt_reward=rng.random(steps).astype(np.float32),
        success=np.zeros(steps, bool),
        view_rewards=rng.standard_normal((steps, 1)).astype(np.float32),
    )


def same(a: Episode, b: Episode) -> bool:
    return (a.actor_id, a.episode) == (b.actor_id, b.episode) and all(
        np.array_equal(getattr(a, k), getattr(b, k)) for k in ("obs", "action", "reward")
    )


def test_round_trip_in_order_across_reopen(tmp_path):
    eps = [episode("a", 0), episode("b", 0, steps=3), episode("a", 1)]
    log = EpisodeLog(tmp_path / "episodes.log")
    assert all(log.append(ep) for ep in eps)
    log.close()
    again = EpisodeLog(tmp_path / "episodes.log")
    back = list(again)
    assert len(back) == 3 and all(same(x, y) for x, y in zip(eps, back, strict=True))
    assert (again.episodes, again.steps) == (3, 17)
    assert ("a", 1) in again and ("b", 1) not in again


def test_duplicates_are_dropped_even_after_reopen(tmp_path):
    log = EpisodeLog(tmp_path / "episodes.log")
    assert log.append(episode("a", 0))
    assert not log.append(episode("a", 0))
    log.close()
    log = EpisodeLog(tmp_path / "episodes.log")
    assert not log.append(episode("a", 0))
    assert log.append(episode("a", 1))
    assert [ep.episode for ep in log] == [0, 1]


def test_a_torn_tail_is_cut_and_the_log_stays_usable(tmp_path):
    path = tmp_path / "episodes.log"
    log = EpisodeLog(path)
    log.append(episode("a", 0))
    log.append(episode("a", 1))
    log.close()
    whole = path.stat().st_size
    with open(path, "r+b") as f:  # a crash in the middle of writing the last record
        f.truncate(whole - 10)
    log = EpisodeLog(path)
    assert [ep.episode for ep in log] == [0]
    assert log.append(episode("a", 1))  # the unacknowledged episode is resent and stored
    assert [ep.episode for ep in log] == [0, 1]


def test_damage_in_the_middle_is_quarantined_in_one_line_not_lost_or_fatal(tmp_path, caplog):
    path = tmp_path / "episodes.log"
    log = EpisodeLog(path)
    for i in range(3):
        log.append(episode("a", i))
    log.close()
    data = bytearray(path.read_bytes())
    data[40] ^= 0xFF  # inside the first record's payload
    path.write_bytes(bytes(data))
    with caplog.at_level("WARNING", logger="tadpole.learner.episode_log"):
        log = EpisodeLog(path)
        assert [ep.episode for ep in log] == [1, 2]
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and "record at byte 0 quarantined (" in lines[0]
    assert "checksum" in lines[0] and "\n" not in lines[0]
    (copy,) = (tmp_path / "quarantine").iterdir()
    assert copy.read_bytes() == bytes(data[: copy.stat().st_size])  # the record, kept aside
    assert log.records == 3 and log.append(episode("a", 0))  # its episode may come again


def test_a_broken_record_marker_still_needs_a_human(tmp_path):
    path = tmp_path / "episodes.log"
    log = EpisodeLog(path)
    for i in range(2):
        log.append(episode("a", i))
    log.close()
    data = bytearray(path.read_bytes())
    data[0] ^= 0xFF  # the first record's marker: no boundary to go on from
    path.write_bytes(bytes(data))
    with pytest.raises(LogCorrupt, match="bad record marker at byte 0"):
        EpisodeLog(path)


def test_a_record_the_learner_refuses_is_quarantined_on_replay(tmp_path, caplog):
    """Before: an action of 1.5 passed the codec, was logged, and every resume died on it."""
    from tadpole.common.episodes import EpisodeError, encode_record

    path = tmp_path / "episodes.log"
    bad = episode("a", 1)
    object.__setattr__(bad, "action", np.full_like(bad.action, 1.5))
    with open(path, "wb") as f:
        f.write(
            encode_record(episode("a", 0)) + encode_record(bad) + encode_record(episode("a", 2))
        )

    def check(ep: Episode) -> None:
        if np.abs(ep.action).max() > 1:
            raise EpisodeError("action 1.5 is outside [-1, 1]")

    log = EpisodeLog(path)
    with caplog.at_level("WARNING", logger="tadpole.learner.episode_log"):
        kept = [(i, ep.episode) for i, ep in log.replay(check)]
        assert [(i, ep.episode) for i, ep in log.replay(check)] == kept  # and again
    assert kept == [(0, 0), (2, 2)]
    assert len(caplog.records) == 2 and "outside [-1, 1]" in caplog.records[0].getMessage()
    assert len(list((tmp_path / "quarantine").iterdir())) == 1  # copied aside once


class FullDisk:
    """`os.pwrite` that writes part of its data, then fails with ENOSPC, `failures` times."""

    def __init__(self, real, failures: int = 1):
        self.real, self.failures = real, failures

    def __call__(self, fd, data, offset):
        import errno

        if self.failures:
            self.failures -= 1
            self.real(fd, bytes(data[: len(data) // 2]), offset)
            raise OSError(errno.ENOSPC, "No space left on device")
        return self.real(fd, data, offset)


def test_a_failed_write_is_rolled_back_and_the_retry_stores_the_episode_once(tmp_path, monkeypatch):
    """Before: on ENOSPC the failed record stayed in the file's buffer and was written out
    again with the retry: the episode was stored twice."""
    import os

    from tadpole.learner import episode_log

    path = tmp_path / "episodes.log"
    log = EpisodeLog(path)
    assert log.append(episode("a", 0))
    good = path.stat().st_size
    monkeypatch.setattr(episode_log.os, "pwrite", FullDisk(os.pwrite))
    with pytest.raises(OSError, match="No space left"):
        log.append(episode("a", 1))
    assert path.stat().st_size == good and ("a", 1) not in log  # rolled back
    assert log.append(episode("a", 1))  # the actor's retry
    assert not log.append(episode("a", 1))
    log.close()
    again = EpisodeLog(path)
    assert [(ep.actor_id, ep.episode) for ep in again] == [("a", 0), ("a", 1)]
    assert again.records == 2


def test_a_reader_never_cuts_the_record_the_writer_is_writing(tmp_path):
    from tadpole.common.episodes import MAGIC, encode_episode
    from tadpole.common.episodes import RECORD_HEADER as _HEADER

    path = tmp_path / "episodes.log"
    writer = EpisodeLog(path)
    writer.append(episode("a", 0))
    # The writer is half-way through the next record (header and part of the payload out).
    payload = encode_episode(episode("a", 1))
    record = _HEADER.pack(MAGIC, len(payload), zlib.crc32(payload)) + payload
    half = len(record) // 2
    with open(path, "ab") as f:
        f.write(record[:half])
    size = path.stat().st_size
    reader = EpisodeLog(path, readonly=True)
    assert [ep.episode for ep in reader] == [0]  # it stops before the torn record
    assert path.stat().st_size == size  # and leaves it alone
    with pytest.raises(PermissionError, match="read-only"):
        reader.append(episode("b", 0))
    with open(path, "ab") as f:  # the writer finishes the record
        f.write(record[half:])
    assert [ep.episode for ep in EpisodeLog(path, readonly=True)] == [0, 1]
    with pytest.raises(FileNotFoundError, match="no episode log"):
        EpisodeLog(tmp_path / "missing.log", readonly=True)
    writer.close()
