"""Dynamic batching across concurrent requests, for any protocol and any batched function.

Requests queue up; one worker thread takes the first, waits up to `max_delay_s` (counted from
when that first request was queued) for more, up to `max_batch` units, and calls the batched
function once. With `idle_s` set, a batch also closes once no new request has arrived for that
long, so a lone request waits only `idle_s`.

With `settle_s` set, the next batch stays open that long after each model call, so the clients
just answered can send again and join it. Requests that name their `caller` (a key per client:
the servers pass the client's id or its peer) are batched by who is active, not by the clock
alone: the callers of the last two batches are the ones expected, and a batch closes as soon as
every one of them has a request in it (so a lone client never waits), when it is full, or when
the wait above ends for the missing ones (a client that went away costs at most two such
waits). Only the arrival that completes a batch wakes the worker gathering it. Before any
caller is known (the first batch), the clock alone decides. This is how dynamic batchers that
wait for known-active clients fill their batches: closed-loop clients answered by one model
call come back into one batch instead of splitting into groups that take turns. The queue is
bounded (`QueueFull` when it is full), expired requests are dropped before they are computed,
and a batch that fails is retried request by request so one bad request cannot spoil the
others. Results come back as `concurrent.futures.Future`s, which thread-pool servers wait on
and asyncio servers wrap.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Hashable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Generic, TypeVar

T = TypeVar("T")
R = TypeVar("R")


CALLER_HEADER = "tadpole-caller"
"""Call metadata (gRPC) or header (HTTP) naming the client object a request came from: one
random id per client, so clients sharing a connection (gRPC shares one per process and
target) are still told apart by `caller`."""


def grpc_caller(context) -> str:
    """The `caller` of a gRPC call: its CALLER_HEADER (cut to 64 characters), else its peer."""
    for key, value in context.invocation_metadata() or ():
        if key == CALLER_HEADER:
            return "id:" + str(value)[:64]
    return "peer:" + context.peer()


def http_caller(headers, client: tuple[str, int] | None) -> str:
    """The `caller` of an HTTP request: its CALLER_HEADER, else its connection's address."""
    value = headers.get(CALLER_HEADER)
    if value:
        return "id:" + value[:64]
    return f"peer:{client[0]}:{client[1]}" if client else "peer:?"


class QueueFull(RuntimeError):
    """The batcher's queue is full; the caller should back off and retry."""


class DeadlineExpired(TimeoutError):
    """The request's deadline passed before it was computed; it was dropped."""


class BatcherClosed(RuntimeError):
    """The batcher was closed before the request was computed."""


@dataclass
class _Pending(Generic[T, R]):
    payload: T
    size: int
    deadline: float | None  # time.monotonic() seconds
    queued_at: float
    caller: Hashable | None = None
    future: Future[R] = field(default_factory=Future)


@dataclass
class BatcherStats:
    """Counters, read by metrics and benchmarks."""

    batches: int = 0
    items: int = 0
    units: int = 0
    expired: int = 0
    rejected: int = 0
    batch_units: deque[int] = field(default_factory=lambda: deque(maxlen=100_000))
    """Units per batch, most recent last (bounded)."""


class DynamicBatcher(Generic[T, R]):
    """Collects payloads from many threads into batches for `fn(payloads) -> results`."""

    def __init__(
        self,
        fn: Callable[[Sequence[T]], Sequence[R]],
        *,
        max_batch: int,
        max_delay_s: float,
        max_queue: int,
        idle_s: float | None = None,
        settle_s: float | None = None,
        name: str = "batcher",
        on_batch: Callable[[int, int, float], None] | None = None,
    ):
        if max_batch < 1 or max_queue < 1 or max_delay_s < 0:
            raise ValueError("max_batch and max_queue must be >= 1 and max_delay_s >= 0")
        self.fn = fn
        self.max_batch = max_batch
        self.max_delay_s = max_delay_s
        self.max_queue = max_queue
        self.idle_s = idle_s
        self.settle_s = settle_s
        self._last_done = 0.0
        self._recent: deque[frozenset[Hashable]] = deque(maxlen=2)
        """The callers of the last two batches: the ones a new batch expects."""
        self.on_batch = on_batch
        self.stats = BatcherStats()
        self._queue: deque[_Pending[T, R]] = deque()
        self._gathering = False
        """Whether the worker is gathering a batch: then an arrival wakes it only when it
        completes the batch (`_missing` empty, or `_room` used up)."""
        self._missing: set[Hashable] | None = None
        self._room = 0
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    @property
    def depth(self) -> int:
        """Requests waiting, not yet taken into a batch."""
        return len(self._queue)

    def submit(
        self,
        payload: T,
        size: int = 1,
        deadline: float | None = None,
        caller: Hashable | None = None,
    ) -> Future[R]:
        """Queue one payload of `size` units; `deadline` is a time.monotonic() instant;
        `caller` names the client it came from (see the module docstring).

        Raises QueueFull when `max_queue` requests are waiting.
        """
        pending: _Pending[T, R] = _Pending(payload, size, deadline, time.monotonic(), caller)
        with self._cond:
            if self._closed:
                raise BatcherClosed("the batcher is closed")
            if len(self._queue) >= self.max_queue:
                self.stats.rejected += 1
                raise QueueFull(f"queue full: {len(self._queue)} requests waiting")
            self._enqueue(pending)
        return pending.future

    def _enqueue(self, pending: _Pending[T, R]) -> None:
        """Queue `pending` (the lock held); wake the worker if it waits for it.

        While a batch is gathered, only the arrival that completes it (the last expected
        caller, or the units that fill it) wakes the worker: the others would only wake it to
        wait again, a thread hand-off each on the servers' critical path."""
        self._queue.append(pending)
        if not self._gathering:
            self._cond.notify()
            return
        self._room -= pending.size
        if self._missing is not None:
            self._missing.discard(pending.caller)
        if self._room <= 0 or (self._missing is not None and not self._missing):
            self._cond.notify()

    def submit_parts(
        self,
        parts: Sequence[T],
        sizes: Sequence[int],
        join: Callable[[list[R]], R],
        deadline: float | None = None,
        caller: Hashable | None = None,
    ) -> Future[R]:
        """Queue a large request cut into `parts`, one part at a time; `join` merges the results.

        Part i+1 is queued, at the back, only once part i is computed, so requests that arrive
        meanwhile are computed between a large request's parts instead of waiting for all of
        them. QueueFull can only come for the first part. Cancelling the returned future, or
        its deadline passing, drops the parts not yet computed (DeadlineExpired).
        """
        if len(parts) != len(sizes) or not parts:
            raise ValueError("give one size per part, and at least one part")
        if len(parts) == 1:
            return self.submit(parts[0], sizes[0], deadline, caller)
        whole: Future[R] = Future()
        results: list[R] = []
        current: list[Future[R]] = []

        def queue(i: int) -> None:
            pending: _Pending[T, R] = _Pending(
                parts[i], sizes[i], deadline, time.monotonic(), caller
            )
            with self._cond:
                if self._closed:
                    raise BatcherClosed("the batcher is closed")
                if i == 0 and len(self._queue) >= self.max_queue:
                    self.stats.rejected += 1
                    raise QueueFull(f"queue full: {len(self._queue)} requests waiting")
                current.append(pending.future)
                pending.future.add_done_callback(lambda f: part_done(i, f))
                self._enqueue(pending)

        def part_done(i: int, part: Future[R]) -> None:
            if whole.done():
                return
            if part.cancelled():
                whole.cancel()
                return
            error = part.exception()
            if error is not None:
                _fail(whole, error)
                return
            results.append(part.result())
            if i + 1 == len(parts):
                try:
                    whole.set_result(join(results))
                except Exception as e:
                    _fail(whole, e)
                return
            try:
                queue(i + 1)
            except Exception as e:  # closed meanwhile
                _fail(whole, e)

        def whole_done(f: Future[R]) -> None:
            if f.cancelled() and current:
                current[-1].cancel()

        queue(0)
        whole.add_done_callback(whole_done)
        return whole

    def close(self, timeout: float | None = 5.0) -> None:
        """Stop taking work; fail what is still queued; wait for the running batch."""
        with self._cond:
            self._closed = True
            left = list(self._queue)
            self._queue.clear()
            self._cond.notify_all()
        for p in left:
            if p.future.set_running_or_notify_cancel():
                p.future.set_exception(BatcherClosed("the batcher closed before this ran"))
        self._thread.join(timeout)

    def _take_batch(self) -> list[_Pending[T, R]] | None:
        """Block for the first request, then gather more until full or the wait is over.

        The wait ends at the later of `max_delay_s` after the first request and `settle_s`
        after the last model call (or `idle_s` after the last arrival), or as soon as every
        caller of the last two batches has a request in, when the requests name callers."""
        with self._cond:
            while not self._queue and not self._closed:
                self._cond.wait()
            if self._closed:
                return None
            first = self._queue.popleft()
            batch, units = [first], first.size
            until = first.queued_at + self.max_delay_s
            if self.settle_s is not None:  # let the callers just answered send again
                until = max(until, self._last_done + self.settle_s)
            # Idle time counts from the later of the last arrival and the start of gathering.
            last_arrival = max(
                self._queue[-1].queued_at if self._queue else 0.0, first.queued_at, time.monotonic()
            )
            expected: set[Hashable] = set().union(*self._recent)
            known = first.caller is not None and bool(expected)  # else: by the clock alone
            present = {first.caller}
            try:
                while units < self.max_batch:
                    if not self._queue:
                        if known and expected <= present:  # everyone active is in: go now
                            break
                        close_at = until
                        if self.idle_s is not None:
                            close_at = min(until, last_arrival + self.idle_s)
                        remaining = close_at - time.monotonic()
                        if remaining <= 0 or self._closed:
                            break
                        # Arrivals from now on wake us only when they complete the batch.
                        self._gathering = True
                        self._missing = expected - present if known else None
                        self._room = self.max_batch - units
                        self._cond.wait(remaining)  # (the lock is ours again from here on)
                        continue
                    if units + self._queue[0].size > self.max_batch:
                        break
                    nxt = self._queue.popleft()
                    last_arrival = max(last_arrival, nxt.queued_at)
                    batch.append(nxt)
                    present.add(nxt.caller)
                    units += nxt.size
            finally:  # the lock is released with the batch: arrivals wake the worker again
                self._gathering = False
            return batch

    def _live(self, batch: list[_Pending[T, R]]) -> list[_Pending[T, R]]:
        """Drop cancelled and expired requests (expired ones get DeadlineExpired)."""
        now, live = time.monotonic(), []
        for p in batch:
            if p.deadline is not None and p.deadline <= now:
                self.stats.expired += 1
                if p.future.set_running_or_notify_cancel():
                    p.future.set_exception(DeadlineExpired("deadline passed while queued"))
            elif p.future.set_running_or_notify_cancel():
                live.append(p)
        return live

    def _compute(self, batch: list[_Pending[T, R]]) -> None:
        started = time.perf_counter()
        self._recent.append(frozenset(p.caller for p in batch if p.caller is not None))
        try:
            results = self.fn([p.payload for p in batch])
            if len(results) != len(batch):
                raise RuntimeError(f"batched fn gave {len(results)} results for {len(batch)}")
        except Exception as e:  # isolate the culprit: retry one by one
            if len(batch) == 1:
                batch[0].future.set_exception(e)
                return
            for p in batch:
                try:
                    p.future.set_result(self.fn([p.payload])[0])
                except Exception as single:
                    p.future.set_exception(single)
            return
        for p, r in zip(batch, results, strict=True):
            p.future.set_result(r)
        units = sum(p.size for p in batch)
        self.stats.batches += 1
        self.stats.items += len(batch)
        self.stats.units += units
        self.stats.batch_units.append(units)
        if self.on_batch is not None:
            self.on_batch(len(batch), units, time.perf_counter() - started)

    def _run(self) -> None:
        while True:
            batch = self._take_batch()
            if batch is None:
                return
            live = self._live(batch)
            if live:
                self._compute(live)
                self._last_done = time.monotonic()


def _fail(future: Future, error: BaseException) -> None:
    """Set `error` on a future unless it is already done (a cancel may have won the race)."""
    try:
        future.set_exception(error)
    except Exception:  # InvalidStateError: done already
        pass
