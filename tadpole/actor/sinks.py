"""Where the actor's complete episodes go: the learner (`Outbox`, exactly once: an episode
leaves only when its acknowledgement arrives) or a local file (`EpisodeFile`: the checksummed
records of the learner's log, which `tadpole.common.episodes.read_episodes` reads back)."""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from tadpole.actor.learner_link import LearnerLink
from tadpole.actor.links import POLL_S, ActorError, Stopped
from tadpole.common.episodes import Episode, encode_episode, encode_record, read_episodes

__all__ = ["ActorStats", "EpisodeFile", "Outbox", "read_episodes"]


@dataclass
class ActorStats:
    """Counters, read by the progress line and by tests."""

    env_steps: int = 0  # agent steps, summed over envs
    episodes: int = 0  # complete episodes handed to the outbox / file
    delivered: int = 0  # acknowledged by the learner (or written to the file)
    duplicates: int = 0  # of those, acks that said the learner already had it
    eval_episodes: int = 0
    random_steps: int = 0  # env steps whose actions were seed-phase random
    rounds: int = 0
    paused: bool = False  # waiting for acknowledgements before the next round
    pause_reason: str = ""
    text_reward_sum: float = 0.0  # over all steps, for the mean on progress lines
    video_replays: int = 0  # --video episodes replayed to a new session after a broken stream
    last_gt_return: float = math.nan  # mean over the last round's episodes
    last_eval_video: str = ""
    learner_env_steps: int = 0  # from the last EpisodeAck


class Outbox:
    """Complete episodes waiting for the learner's acknowledgement, sent in order by a thread.

    An episode leaves only when its EpisodeAck arrives, so a learner restart costs a resend,
    never an episode. `request_eval` on an ack is remembered for the next round.
    """

    def __init__(self, link: LearnerLink, stats: ActorStats, capacity: int) -> None:
        self.link = link
        self._stats = stats
        self.capacity = capacity
        self._pending: deque[tuple[Episode, bytes]] = deque()
        self._cond = threading.Condition()
        self._stop = threading.Event()  # set once the flush is over
        self.eval_requested = threading.Event()
        self.failure: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="tadpole-outbox", daemon=True)
        self._thread.start()

    def __len__(self) -> int:
        """Episodes not yet acknowledged (the one being sent included)."""
        with self._cond:
            return len(self._pending)

    def put(self, episode: Episode) -> None:
        """Queues a complete episode for sending."""
        payload = encode_episode(episode)
        with self._cond:
            self._pending.append((episode, payload))
            self._cond.notify_all()

    def has_room(self, n: int) -> bool:
        """True when n more episodes fit in the backlog."""
        with self._cond:
            return len(self._pending) + n <= self.capacity

    def wait(self, timeout: float) -> None:
        """Sleeps until an acknowledgement arrives (or `timeout`)."""
        with self._cond:
            self._cond.wait(timeout)

    def check(self) -> None:
        """Raises the sender's fatal error, if it had one."""
        if self.failure is not None:
            raise ActorError(str(self.failure))

    def _run(self) -> None:
        """Sends the oldest pending episode until acknowledged, then the next."""
        while True:
            with self._cond:
                while not self._pending and not self._stop.is_set():
                    self._cond.wait()
                if self._stop.is_set():
                    return
                episode, payload = self._pending[0]
            try:
                ack = self.link.put(episode, payload, self._stop)
            except Stopped:
                return
            except BaseException as e:  # fatal: the actor stops (see check())
                self.failure = e
                with self._cond:
                    self._cond.notify_all()
                return
            with self._cond:
                self._pending.popleft()
                self._stats.delivered += 1
                self._stats.duplicates += int(ack.duplicate)
                self._stats.learner_env_steps = int(ack.env_steps)
                if ack.request_eval:
                    self.eval_requested.set()
                self._cond.notify_all()

    def flush(self, timeout_s: float) -> int:
        """Waits up to `timeout_s` for every episode to be acknowledged; returns how many were
        not. The sender stops either way."""
        until = time.monotonic() + timeout_s
        with self._cond:
            while self._pending and self.failure is None:
                left = until - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(min(left, POLL_S))
            remaining = len(self._pending)
            self._stop.set()
            self._cond.notify_all()
        self._thread.join(timeout=5.0)
        return remaining


class EpisodeFile:
    """`--learner none --output FILE`: episodes appended to a local file, each as soon as it is
    complete, as the records of the learner's log (`encode_record`: checksummed, so a torn or
    damaged record is detected; `read_episodes` reads either file)."""

    def __init__(self, path: str | Path | None, stats: ActorStats) -> None:
        self.path = None if path is None else Path(path)
        self._stats = stats
        self._file: BinaryIO | None = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "ab")  # noqa: SIM115 (closed in close())
        self.eval_requested = threading.Event()  # never set: there is no learner to ask

    def __len__(self) -> int:
        return 0

    def put(self, episode: Episode) -> None:
        """Appends one episode (flushed to the OS at once; a torn tail is detected by
        read_episodes)."""
        if self._file is not None:
            self._file.write(encode_record(episode))
            self._file.flush()
        self._stats.delivered += 1

    def has_room(self, n: int) -> bool:
        return True

    def wait(self, timeout: float) -> None:
        time.sleep(timeout)

    def check(self) -> None:
        return None

    def flush(self, timeout_s: float) -> int:
        """Closes the file; nothing is ever left unwritten."""
        if self._file is not None:
            self._file.close()
            self._file = None
        return 0
