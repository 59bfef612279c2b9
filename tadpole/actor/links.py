"""The actor's links to its peers, the part they share: the one retry loop, its errors and
its waits. The links themselves are `tadpole.actor.reward_link` (image Score requests, or one
Video-TADPoLe stream per episode) and `tadpole.actor.learner_link` (Act, PutEpisode, GetInfo).

Retries live in one layer: every call here fails fast (the reward client is made with
`retry=False`, the learner channel has no retry policy) and `Retrier` alone retries it, with
capped exponential backoff and jitter, on the transient codes of
`tadpole.common.channels.RETRYABLE` only. INTERNAL and UNKNOWN stop the actor with the
server's reason: a deterministic failure would repeat forever with the same seeds.
"""

from __future__ import annotations

import random
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from typing import TypeVar

import grpc

from tadpole.actor.config import ActorConfig
from tadpole.common.channels import RETRYABLE, Tls, describe

T = TypeVar("T")

POLL_S = 0.1  # how often a blocked wait looks at the stop flag


class Stopped(Exception):
    """The actor was asked to stop while waiting; whatever was in flight is abandoned."""


class ActorError(RuntimeError):
    """A failure retrying cannot fix (bad settings, a peer that refuses our requests)."""


def say(message: str, *, err: bool = False) -> None:
    """One line for the person running the actor (progress on stdout, problems on stderr)."""
    print(f"tadpole actor: {message}", file=sys.stderr if err else sys.stdout, flush=True)


# --- retries ----------------------------------------------------------------------------------


class Backoff:
    """Capped exponential backoff with jitter: waits of up to initial * 2^n, at most `maximum`."""

    def __init__(self, initial_s: float, maximum_s: float, rng: random.Random) -> None:
        self.initial_s = initial_s
        self.maximum_s = maximum_s
        self._rng = rng
        self.failures = 0

    def wait(self, stop: threading.Event) -> None:
        """Sleeps the next backoff interval ("equal jitter": half fixed, half random)."""
        cap = min(self.maximum_s, self.initial_s * 2.0 ** min(self.failures, 30))
        self.failures += 1
        if stop.wait(cap / 2 + self._rng.uniform(0, cap / 2)):
            raise Stopped


def wait_future(future: Future[T] | grpc.Future, stop: threading.Event) -> T:
    """The future's result; Stopped (after cancelling it) if `stop` is set first."""
    done = threading.Event()
    future.add_done_callback(lambda _: done.set())
    while not done.wait(POLL_S):
        if stop.is_set():
            future.cancel()
            raise Stopped
    return future.result()


class EitherEvent(threading.Event):
    """Set when either of two events is (read-only: `is_set` and `wait` only)."""

    def __init__(self, a: threading.Event, b: threading.Event) -> None:
        super().__init__()
        self._a, self._b = a, b

    def is_set(self) -> bool:
        return self._a.is_set() or self._b.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        until = None if timeout is None else time.monotonic() + timeout
        while not self.is_set():
            left = POLL_S if until is None else min(POLL_S, until - time.monotonic())
            if left <= 0:
                return False
            self._a.wait(left)
        return True


class Retrier:
    """Runs one kind of call until it succeeds, retrying RETRYABLE failures with backoff.

    Says once when a peer becomes unreachable and once when it is back, not on every attempt.
    """

    def __init__(self, peer: str, config: ActorConfig, rng: random.Random) -> None:
        self.peer = peer
        self._config = config
        self._rng = rng
        self.failures = 0  # failed attempts, over the actor's life
        self.last_error = ""

    def note_failure(self, what: str, error: grpc.RpcError) -> None:
        """Counts a failure the caller recovers from itself (a broken video stream)."""
        self.failures += 1
        self.last_error = f"{what}: {describe(error)}"
        say(f"{self.peer}: {self.last_error}; the episode will be replayed", err=True)

    def call(
        self,
        what: str,
        attempt: Callable[[], T],
        stop: threading.Event,
        *,
        also: tuple[type[Exception], ...] = (),
    ) -> T:
        """attempt() until it returns; ActorError for a non-retryable status; Stopped on stop.

        `also`: exception types (besides retryable RpcErrors) that mean "try again"."""
        backoff = Backoff(self._config.backoff_initial_s, self._config.backoff_max_s, self._rng)
        failing_since = 0.0
        while True:
            if stop.is_set():
                raise Stopped
            started = time.monotonic()
            try:
                result = attempt()
            except (grpc.RpcError, *also) as e:
                if stop.is_set():  # a normal finish closes channels under calls: no retry, no word
                    raise Stopped from None
                if isinstance(e, grpc.RpcError):
                    if e.code() not in RETRYABLE:
                        raise ActorError(f"{what} on {self.peer} failed: {describe(e)}") from None
                    self.last_error = f"{what}: {describe(e)}"
                else:
                    self.last_error = f"{what}: {type(e).__name__}: {e}"
                self.failures += 1
                if backoff.failures == 0:
                    failing_since = started
                    say(f"{self.peer}: {self.last_error}; retrying with backoff", err=True)
                backoff.wait(stop)
                continue
            if backoff.failures:
                waited = time.monotonic() - failing_since
                say(
                    f"{self.peer}: {what} works again after {backoff.failures} failed tries "
                    f"({waited:.1f} s)",
                    err=True,
                )
            return result


def tls_setting(value: str | None) -> Tls:
    """An actor's `--reward-tls`/`--learner-tls`: unset is plaintext, 'system' the system
    roots, anything else a CA file."""
    if value is None:
        return False
    return True if value == "system" else value
