"""The dynamic batcher on its own: batching, waiting, bounds, deadlines, isolation, parts.

Events order what the tests need ordered (`Recorder.entered`, `Recorder.gate`); no sleeps.
"""

from __future__ import annotations

import threading
import time

import pytest

from tadpole.common.batcher import BatcherClosed, DeadlineExpired, DynamicBatcher, QueueFull


class Recorder:
    """A batched function that records its batches; optionally slow or failing on 'bad'."""

    def __init__(self):
        self.batches: list[list] = []
        self.gate = threading.Event()
        self.gate.set()
        self.entered = threading.Event()
        """Set once the worker is inside the function (holding its batch)."""

    def __call__(self, items):
        self.batches.append(list(items))
        self.entered.set()
        assert self.gate.wait(60), "the test never opened the gate"
        if "bad" in items:
            raise RuntimeError("bad item")
        return [f"done:{x}" for x in items]


def test_concurrent_submissions_share_a_batch():
    fn = Recorder()
    fn.gate.clear()  # hold the worker so submissions pile up
    b = DynamicBatcher(fn, max_batch=8, max_delay_s=0.01, max_queue=100)
    first = b.submit("warm")  # taken at once, then blocks in fn
    assert fn.entered.wait(30)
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


def test_a_lone_request_waits_for_company_until_max_delay_then_goes_alone():
    fn = Recorder()
    b = DynamicBatcher(fn, max_batch=64, max_delay_s=0.03, max_queue=10)
    started = time.monotonic()
    assert b.submit("x").result(30) == "done:x"
    assert time.monotonic() - started >= 0.03 and fn.batches == [["x"]]
    b.close()


def test_full_queue_rejects_at_once():
    fn = Recorder()
    fn.gate.clear()
    b = DynamicBatcher(fn, max_batch=1, max_delay_s=0.0, max_queue=2)
    running = b.submit("running")
    assert fn.entered.wait(30)  # the worker holds "running"; the queue is empty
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
    assert fn.entered.wait(30)
    doomed = b.submit("late", deadline=time.monotonic() + 0.01)
    alive = b.submit("fine", deadline=time.monotonic() + 300)
    while time.monotonic() <= doomed_deadline(b):  # the clock itself orders this
        time.sleep(0.005)
    fn.gate.set()
    with pytest.raises(DeadlineExpired):
        doomed.result(5)
    assert alive.result(5) == "done:fine"
    assert ["late"] not in fn.batches and b.stats.expired == 1
    b.close()


def doomed_deadline(b: DynamicBatcher) -> float:
    """The earliest deadline among the queued requests."""
    return min(p.deadline for p in b._queue if p.deadline is not None)


def test_cancelled_requests_are_skipped():
    fn = Recorder()
    fn.gate.clear()
    b = DynamicBatcher(fn, max_batch=1, max_delay_s=0.0, max_queue=10)
    b.submit("blocker")
    assert fn.entered.wait(30)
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
    assert fn.entered.wait(30)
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
    assert fn.entered.wait(30)
    queued = b.submit("queued")
    closer = threading.Thread(target=b.close, kwargs={"timeout": 60})
    closer.start()
    while not b._closed:  # close() has failed the queue; now let the running batch finish
        time.sleep(0.005)
    fn.gate.set()
    closer.join(60)
    with pytest.raises(BatcherClosed):
        queued.result(5)
    with pytest.raises(BatcherClosed):
        b.submit("late")


def test_settle_keeps_the_next_batch_open_for_callers_just_answered():
    """Closed-loop callers answered by one model call resubmit a little later; with a settle
    window they land in one batch (max delay 0 would close each at once). The window is long
    (60 s) and the batch closes by size, so the callers' spacing does not matter."""
    fn = Recorder()
    b = DynamicBatcher(fn, max_batch=3, max_delay_s=0.0, max_queue=100, settle_s=60.0)
    assert b.submit("first").result(30) == "done:first"
    futures = [b.submit(i) for i in range(3)]
    assert [f.result(30) for f in futures] == ["done:0", "done:1", "done:2"]
    assert fn.batches[1:] == [[0, 1, 2]]
    b.close()


def test_without_settle_a_lone_request_goes_at_once():
    fn = Recorder()
    b = DynamicBatcher(fn, max_batch=8, max_delay_s=0.0, max_queue=100, settle_s=None)
    assert b.submit("first").result(30) == "done:first"
    assert b.submit(0).result(30) == "done:0"
    assert fn.batches == [["first"], [0]]
    b.close()


# -- a large request in parts ---------------------------------------------------------------


def join(results):
    return "+".join(results)


def test_parts_are_queued_one_at_a_time_so_a_later_request_runs_between_them():
    """A large request cut in 4 parts: a small request that arrives while part 0 is in the
    model is computed right after part 0, not after all 4."""
    fn = Recorder()
    fn.gate.clear()
    b = DynamicBatcher(fn, max_batch=2, max_delay_s=0.0, max_queue=100)
    big = b.submit_parts(["p0", "p1", "p2", "p3"], [2, 2, 2, 2], join)
    assert fn.entered.wait(30)  # part 0 is in the model; parts 1..3 are not queued yet
    assert b.depth == 0
    small = b.submit("small")
    fn.gate.set()
    assert small.result(30) == "done:small"
    assert big.result(30) == "done:p0+done:p1+done:p2+done:p3"
    assert fn.batches == [["p0"], ["small"], ["p1"], ["p2"], ["p3"]]
    assert max(b.stats.batch_units) <= 2
    b.close()


def test_a_cancelled_request_computes_no_further_part():
    fn = Recorder()
    fn.gate.clear()
    b = DynamicBatcher(fn, max_batch=2, max_delay_s=0.0, max_queue=100)
    big = b.submit_parts(["p0", "p1", "p2"], [2, 2, 2], join)
    assert fn.entered.wait(30)
    assert big.cancel()  # the client went away while part 0 was computed
    fn.gate.set()
    assert b.submit("marker").result(30) == "done:marker"
    assert fn.batches == [["p0"], ["marker"]]
    b.close()


def test_a_deadline_that_passes_during_a_part_drops_the_remaining_parts():
    fn = Recorder()
    fn.gate.clear()
    b = DynamicBatcher(fn, max_batch=2, max_delay_s=0.0, max_queue=100)
    deadline = time.monotonic() + 0.05
    big = b.submit_parts(["p0", "p1", "p2"], [2, 2, 2], join, deadline=deadline)
    assert fn.entered.wait(30)
    while time.monotonic() <= deadline:  # the clock itself orders this
        time.sleep(0.005)
    fn.gate.set()
    with pytest.raises(DeadlineExpired):
        big.result(30)
    assert fn.batches == [["p0"]] and b.stats.expired == 1
    b.close()


def test_only_the_first_part_can_be_refused_and_a_failing_part_fails_the_whole():
    fn = Recorder()
    fn.gate.clear()
    b = DynamicBatcher(fn, max_batch=1, max_delay_s=0.0, max_queue=1)
    b.submit("blocker")
    assert fn.entered.wait(30)
    queued = b.submit("queued")
    with pytest.raises(QueueFull):
        b.submit_parts(["p0", "p1"], [1, 1], join)
    fn.gate.set()
    assert queued.result(30) == "done:queued"
    failing = b.submit_parts(["p0", "bad", "p2"], [1, 1, 1], join)
    with pytest.raises(RuntimeError, match="bad item"):
        failing.result(30)
    assert ["p2"] not in fn.batches
    b.close()


# -- callers: batches close once every active caller is in ---------------------------------


def test_a_lone_caller_never_waits_for_the_delay():
    """A 60 s settle window would hold an anonymous request; a named lone caller goes at once
    (its first request finds no window open: nothing was computed yet)."""
    fn = Recorder()
    b = DynamicBatcher(fn, max_batch=8, max_delay_s=0.0, max_queue=10, settle_s=60.0)
    for i in range(3):
        assert b.submit(i, caller="A").result(30) == f"done:{i}"
    assert fn.batches == [[0], [1], [2]]
    b.close()


def test_a_batch_waits_for_each_caller_of_the_last_batches_then_closes_at_once():
    fn = Recorder()
    fn.gate.clear()
    b = DynamicBatcher(fn, max_batch=8, max_delay_s=0.0, max_queue=10, settle_s=60.0)
    warm = b.submit("warm", caller="A")
    assert fn.entered.wait(30)
    a1, b1 = b.submit("a1", caller="A"), b.submit("b1", caller="B")
    fn.gate.set()
    assert warm.result(30) == "done:warm"
    assert (a1.result(30), b1.result(30)) == ("done:a1", "done:b1")  # both in: went at once
    a2 = b.submit("a2", caller="A")  # B is expected: the batch stays open for it
    b2 = b.submit("b2", caller="B")
    assert (a2.result(30), b2.result(30)) == ("done:a2", "done:b2")
    assert fn.batches == [["warm"], ["a1", "b1"], ["a2", "b2"]]
    b.close()


def test_a_caller_that_went_away_is_waited_for_at_most_two_batches():
    fn = Recorder()
    fn.gate.clear()
    b = DynamicBatcher(fn, max_batch=8, max_delay_s=0.0, max_queue=10, settle_s=0.01)
    b.submit("warm", caller="A")
    assert fn.entered.wait(30)
    pair = [b.submit("a0", caller="A"), b.submit("b0", caller="B")]
    fn.gate.set()
    assert [f.result(30) for f in pair] == ["done:a0", "done:b0"]
    for i in range(2):  # B is gone: each of these waits out the short settle, then goes
        assert b.submit(f"a{i + 1}", caller="A").result(30) == f"done:a{i + 1}"
    assert set().union(*b._recent) == {"A"}  # B is no longer expected
    assert fn.batches[-2:] == [["a1"], ["a2"]]
    b.close()


def test_both_protocols_name_their_callers(serve):
    """A client id header wins; without it the connection's peer names the caller."""
    from tadpole.common.batcher import CALLER_HEADER, grpc_caller, http_caller

    class Context:
        def __init__(self, metadata):
            self.metadata = metadata

        def invocation_metadata(self):
            return self.metadata

        def peer(self):
            return "ipv4:127.0.0.1:5000"

    assert grpc_caller(Context(((CALLER_HEADER, "x" * 100),))) == "id:" + "x" * 64
    assert grpc_caller(Context(())) == "peer:ipv4:127.0.0.1:5000"
    assert http_caller({CALLER_HEADER: "abc"}, ("127.0.0.1", 5)) == "id:abc"
    assert http_caller({}, ("127.0.0.1", 5)) == "peer:127.0.0.1:5"


def test_a_lone_grpc_client_never_waits_for_the_settle_window(serve, frames):
    """Through the real server: with a 60 s settle, only caller tracking lets these return."""
    from tadpole.client import RewardClient

    server = serve(scorer="mock", max_delay_ms=0.0, settle_ms=60_000.0)
    with RewardClient(f"127.0.0.1:{server.port}", timeout_s=30) as client:
        for i in range(3):
            assert len(client.score(frames[:1], "a person standing", [i]).rewards) == 1


def test_before_any_caller_is_known_the_clock_gathers_the_first_batch():
    """The first requests of new callers wait max_delay for company, as anonymous ones do."""
    fn = Recorder()
    b = DynamicBatcher(fn, max_batch=2, max_delay_s=60.0, max_queue=10)
    first = b.submit("a", caller="A")
    second = b.submit("b", caller="B")  # the batch closes by size, not after 60 s
    assert (first.result(30), second.result(30)) == ("done:a", "done:b")
    assert fn.batches == [["a", "b"]]
    b.close()


def watch_gathering(b: DynamicBatcher) -> threading.Event:
    """An event set each time b's worker waits with a timeout: it is gathering a batch."""
    gathering, plain_wait = threading.Event(), b._cond.wait

    def wait(timeout=None):
        if timeout is not None:
            gathering.set()
        return plain_wait(timeout)

    b._cond.wait = wait  # type: ignore[method-assign]
    return gathering


@pytest.mark.parametrize("completes", ["units", "callers"])
def test_the_arrival_that_completes_a_gathering_batch_closes_it_at_once(completes):
    """Arrivals do not wake a worker gathering a batch, except the one that completes it: the
    units that fill it, or the last caller it expects. After the first batch, the settle
    window keeps each batch open for 60 s here."""
    fn = Recorder()
    b = DynamicBatcher(fn, max_batch=3, max_delay_s=0.0, max_queue=10, settle_s=60.0)
    gathering = watch_gathering(b)
    if completes == "callers":  # two batches, so that A and B are the callers expected
        fn.gate.clear()
        warm = b.submit("warm", caller="A")
        assert fn.entered.wait(30)
        pair = [b.submit("a0", caller="A"), b.submit("b0", caller="B")]
        fn.gate.set()
        assert [f.result(30) for f in (warm, *pair)] == ["done:warm", "done:a0", "done:b0"]
        gathering.clear()
        first = b.submit("a1", caller="A")
        assert gathering.wait(30)  # the worker holds a1 and waits for B
        rest = [b.submit("b1", caller="B")]
        expected = ["a1", "b1"]
    else:  # no callers: the clock or a full batch closes it
        assert b.submit("warm").result(30) == "done:warm"  # the first batch goes at once
        gathering.clear()
        first = b.submit("x1")
        assert gathering.wait(30)  # the worker holds x1, waiting up to 60 s for more
        rest = [b.submit("x2"), b.submit("x3")]  # x2 leaves room; x3 fills the batch
        expected = ["x1", "x2", "x3"]
    assert [f.result(30) for f in (first, *rest)] == [f"done:{x}" for x in expected]
    assert fn.batches[-1] == expected
    b.close()
