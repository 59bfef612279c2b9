"""The dynamic batcher on its own: batching, waiting, bounds, deadlines, isolation."""

from __future__ import annotations

import threading
import time

import pytest

from tadpole.common.batcher import BatcherClosed, DeadlineExpired, DynamicBatcher, QueueFull


class Recorder:
    """A batched function that records its batches; optionally slow or failing on 'bad'."""

    def __init__(self, delay: float = 0.0):
        self.batches: list[list] = []
        self.delay = delay
        self.gate = threading.Event()
        self.gate.set()

    def __call__(self, items):
        self.gate.wait(10)
        self.batches.append(list(items))
        if self.delay:
            time.sleep(self.delay)
        if "bad" in items:
            raise RuntimeError("bad item")
        return [f"done:{x}" for x in items]


def test_concurrent_submissions_share_a_batch():
    fn = Recorder()
    fn.gate.clear()  # hold the worker so submissions pile up
    b = DynamicBatcher(fn, max_batch=8, max_delay_s=0.01, max_queue=100)
    first = b.submit("warm")  # taken at once, then blocks in fn
    time.sleep(0.05)
    futures = [b.submit(i) for i in range(6)]
    fn.gate.set()
    assert first.result(5) == "done:warm"
    assert [f.result(5) for f in futures] == [f"done:{i}" for i in range(6)]
    assert fn.batches[1] == list(range(6))
    b.close()


def test_batches_never_exceed_max_batch_units():
    fn = Recorder()
    fn.gate.clear()
    b = DynamicBatcher(fn, max_batch=4, max_delay_s=0.01, max_queue=100)
    futures = [b.submit(i, size=2) for i in range(7)]
    fn.gate.set()
    for f in futures:
        f.result(5)
    assert all(len(batch) <= 2 for batch in fn.batches)
    assert max(b.stats.batch_units) <= 4
    b.close()


def test_a_lone_request_waits_at_most_max_delay():
    fn = Recorder()
    b = DynamicBatcher(fn, max_batch=64, max_delay_s=0.03, max_queue=10)
    started = time.monotonic()
    assert b.submit("x").result(5) == "done:x"
    assert 0.025 <= time.monotonic() - started < 0.5
    b.close()


def test_full_queue_rejects_at_once():
    fn = Recorder()
    fn.gate.clear()
    b = DynamicBatcher(fn, max_batch=1, max_delay_s=0.0, max_queue=2)
    running = b.submit("running")
    time.sleep(0.05)  # the worker holds "running"; the queue is empty
    b.submit(1)
    b.submit(2)
    with pytest.raises(QueueFull):
        b.submit(3)
    assert b.stats.rejected == 1
    fn.gate.set()
    assert running.result(5) == "done:running"
    b.close()


def test_expired_requests_are_dropped_not_computed():
    fn = Recorder()
    fn.gate.clear()
    b = DynamicBatcher(fn, max_batch=1, max_delay_s=0.0, max_queue=10)
    b.submit("blocker")
    time.sleep(0.05)
    doomed = b.submit("late", deadline=time.monotonic() + 0.01)
    alive = b.submit("fine", deadline=time.monotonic() + 30)
    time.sleep(0.05)
    fn.gate.set()
    with pytest.raises(DeadlineExpired):
        doomed.result(5)
    assert alive.result(5) == "done:fine"
    assert ["late"] not in fn.batches and b.stats.expired == 1
    b.close()


def test_cancelled_requests_are_skipped():
    fn = Recorder()
    fn.gate.clear()
    b = DynamicBatcher(fn, max_batch=1, max_delay_s=0.0, max_queue=10)
    b.submit("blocker")
    time.sleep(0.05)
    gone = b.submit("gone")
    assert gone.cancel()
    fn.gate.set()
    b.submit("after").result(5)
    assert ["gone"] not in fn.batches
    b.close()


def test_one_failing_request_does_not_spoil_its_batch():
    fn = Recorder()
    fn.gate.clear()
    b = DynamicBatcher(fn, max_batch=8, max_delay_s=0.01, max_queue=10)
    b.submit("blocker")
    time.sleep(0.05)
    good1, bad, good2 = b.submit("a"), b.submit("bad"), b.submit("b")
    fn.gate.set()
    assert good1.result(5) == "done:a" and good2.result(5) == "done:b"
    with pytest.raises(RuntimeError, match="bad item"):
        bad.result(5)
    b.close()


def test_close_fails_what_is_queued():
    fn = Recorder()
    fn.gate.clear()
    b = DynamicBatcher(fn, max_batch=1, max_delay_s=0.0, max_queue=10)
    b.submit("blocker")
    time.sleep(0.05)
    queued = b.submit("queued")
    threading.Timer(0.1, fn.gate.set).start()
    b.close()
    with pytest.raises(BatcherClosed):
        queued.result(5)
    with pytest.raises(BatcherClosed):
        b.submit("late")


@pytest.mark.parametrize("settle_s", [None, 0.2])
def test_settle_keeps_the_next_batch_open_for_callers_just_answered(settle_s):
    """Closed-loop callers answered by one model call resubmit a little later; with a settle
    window they land in one batch instead of one batch each (max delay 0 closes at once)."""
    fn = Recorder()
    b = DynamicBatcher(fn, max_batch=8, max_delay_s=0.0, max_queue=100, settle_s=settle_s)
    assert b.submit("first").result(5) == "done:first"
    futures = []
    for i in range(3):  # the answered callers come back 20 ms apart
        futures.append(b.submit(i))
        time.sleep(0.02)
    assert [f.result(5) for f in futures] == ["done:0", "done:1", "done:2"]
    if settle_s is None:
        assert fn.batches[1:] == [[0], [1], [2]]
    else:
        assert fn.batches[1:] == [[0, 1, 2]]
    b.close()
