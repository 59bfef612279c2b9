"""The client library against real gRPC servers on port 0 (mock scorer, loopback sockets).

Retries across a server restart and while a model loads, round-robin over two servers,
splitting of batches over the server's limits, deadlines, and the asyncio twin.
"""

from __future__ import annotations

import asyncio
import threading
import time

import grpc
import numpy as np
import pytest

from tadpole.client import (
    AsyncRewardClient,
    RewardClient,
    RewardResult,
    build_request,
    channel_target,
    join_results,
)
from tadpole.protos import reward_pb2_grpc
from tadpole.server.mock import MockScorer
from tadpole.server.scorer import ScoreJob
from tadpole.server.service import RewardServer, ServeConfig

PROMPT = "a person standing"


class CountingScorer(MockScorer):
    """MockScorer (standing in for the model) that counts the requests and frames it scores."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.requests = 0
        self.frames = 0
        self._lock = threading.Lock()

    def score(self, jobs):
        with self._lock:
            self.requests += len(jobs)
            self.frames += sum(j.n for j in jobs)
        return super().score(jobs)


class StatusLog:
    """RequestMetrics that records each gRPC status in order and can fire on one of them."""

    def __init__(self, fire_on: str | None = None, fire=None):
        self.codes: list[str] = []
        self._fire_on, self._fire = fire_on, fire

    def observe_request(self, protocol, status, seconds, frames):
        self.codes.append(status)
        if status == self._fire_on and self._fire is not None:
            self._fire()

    def observe_batch(self, requests, units, seconds):
        pass


def address(server) -> str:
    return f"127.0.0.1:{server.port}"


def direct(frames: np.ndarray, seeds) -> RewardResult:
    """The mock's rewards computed in-process, as one batch (the reference for the client)."""
    job = ScoreJob(frames, PROMPT, np.asarray(list(seeds), np.uint64))
    terms = MockScorer().score([job])[0]
    return RewardResult(terms.reward, terms.align, terms.rec, job.seeds, terms.timesteps)


def assert_same(got: RewardResult, want: RewardResult) -> None:
    for name in ("rewards", "align", "rec"):
        np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=1e-6, atol=0)
    np.testing.assert_array_equal(got.seeds, want.seeds)
    np.testing.assert_array_equal(got.timesteps, want.timesteps)


def many_frames(n: int, side: int = 64) -> np.ndarray:
    return np.random.default_rng(n).integers(0, 256, (n, side, side, 3), dtype=np.uint8)


def test_retry_across_a_server_restart(serve, frames):
    first = serve(scorer="mock")
    port = first.port
    with RewardClient(address(first), timeout_s=20) as client:
        before = client.score(frames[:2], PROMPT, [5, 6])
        first.stop(0)
        started: list[RewardServer] = []

        def restart():
            time.sleep(0.5)
            started.append(serve(scorer="mock", port=port))

        thread = threading.Thread(target=restart)
        begun = time.monotonic()
        thread.start()
        after = client.score(frames[:2], PROMPT, [5, 6])  # waits for the new server
        elapsed = time.monotonic() - begun
        thread.join()
    assert started and started[0].port == port
    assert elapsed >= 0.4  # it really waited for the restart
    assert started[0].core.batcher.stats.items == 1  # ... and the new server answered
    assert_same(after, before)


def test_unavailable_while_loading_is_retried_with_backoff(frames):
    """The server answers UNAVAILABLE until its model loads; gRPC's retry policy retries."""
    release = threading.Event()

    def slow_factory():
        release.wait(30)
        return MockScorer()

    log = StatusLog(fire_on="UNAVAILABLE", fire=release.set)
    server = RewardServer(ServeConfig(port=0, warmup=False), slow_factory, metrics=log)
    server.start()
    try:
        with RewardClient(address(server), timeout_s=20) as client:
            result = client.score(frames[:1], PROMPT, [3])
    finally:
        server.stop(0)
    assert log.codes[0] == "UNAVAILABLE" and log.codes[-1] == "OK"
    assert_same(result, direct(frames[:1], [3]))


def test_round_robin_over_two_servers(serve, frames):
    scorers = [CountingScorer(), CountingScorer()]
    servers = [serve(scorer_factory=lambda s=s: s) for s in scorers]
    with RewardClient([address(s) for s in servers]) as client:
        for i in range(30):
            client.score(frames[i % 8], PROMPT, [i])
    counts = [s.requests for s in scorers]
    assert sum(counts) == 30
    assert min(counts) >= 5, counts  # both servers take a fair share


def test_channel_target_forms():
    assert channel_target("dns:///reward.local:50051") == "dns:///reward.local:50051"
    assert channel_target(["127.0.0.1:1"]) == "127.0.0.1:1"
    assert channel_target(["127.0.0.1:1", "localhost:2"]) == "ipv4:127.0.0.1:1,127.0.0.1:2"
    assert channel_target(["[::1]:1", "[::1]:2"]) == "ipv6:[::1]:1,[::1]:2"
    assert channel_target("127.0.0.1:1, 127.0.0.1:2") == "ipv4:127.0.0.1:1,127.0.0.1:2"
    assert channel_target("ipv4:127.0.0.1:1,127.0.0.1:2") == "ipv4:127.0.0.1:1,127.0.0.1:2"
    with pytest.raises(ValueError, match="one DNS name"):
        channel_target(["a.example:1", "b.example:1"])


def test_batch_over_the_message_limit_is_split_in_order(serve):
    scorer = CountingScorer()
    server = serve(scorer_factory=lambda: scorer, max_message_mb=0.25)
    batch = many_frames(50)  # 50 x 12 KiB = 600 KiB > 256 KiB
    seeds = list(range(100, 150))
    stub = reward_pb2_grpc.RewardServiceStub(grpc.insecure_channel(address(server)))
    with pytest.raises(grpc.RpcError) as e:  # unsplit, the server refuses it
        stub.Score(build_request(batch, PROMPT, seeds, None, None, None, 0), timeout=10)
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    with RewardClient(address(server)) as client:
        result = client.score(batch, PROMPT, seeds)
    assert scorer.requests == 3 and scorer.frames == 50  # 21 + 21 + 8 frames
    assert_same(result, direct(batch, seeds))


def test_batch_over_the_request_frame_limit_is_split(serve):
    scorer = CountingScorer()
    server = serve(scorer_factory=lambda: scorer, max_request_frames=4)
    batch = many_frames(10, side=16)
    with RewardClient(address(server)) as client:
        result = client.score(batch, PROMPT, range(10))
        drawn = client.score(batch, PROMPT)  # no seeds: the server draws them, in order
    assert scorer.requests == 6  # 4 + 4 + 2, twice
    assert_same(result, direct(batch, range(10)))
    assert len(set(drawn.seeds.tolist())) == 10
    assert_same(drawn, direct(batch, drawn.seeds.tolist()))


def test_deadline_is_deadline_exceeded_quickly(serve, frames):
    server = serve(scorer="mock", mock_latency_ms=1500, max_delay_ms=0)
    with RewardClient(address(server), timeout_s=0.3) as client:
        begun = time.monotonic()
        with pytest.raises(grpc.RpcError) as e:
            client.score(frames[:1], PROMPT, [1])
        elapsed = time.monotonic() - begun
    assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert elapsed < 2.0


def test_bad_input_fails_in_the_client_with_a_clear_error(serve, frames):
    server = serve(scorer="mock")
    with RewardClient(address(server)) as client:
        with pytest.raises(ValueError, match="3 seeds for 8 frames"):
            client.score(frames, PROMPT, [1, 2, 3])
        with pytest.raises(ValueError, match="uint8"):
            client.score(frames.astype(np.float32), PROMPT)
        with pytest.raises(ValueError, match="RGB"):
            client.score(frames[..., :2], PROMPT)
        with pytest.raises(grpc.RpcError) as e:  # the server's own checks still apply
            client.score(frames[:1], "")
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    with pytest.raises(ValueError, match="timeout_s"):
        RewardClient(address(server), timeout_s=0)


def test_join_results_keeps_chunk_order_and_calls_without_deadline_work(serve, frames):
    """Raw stub calls with no deadline (gRPC reports ~infinite time left) are served too."""
    server = serve(scorer="mock")
    stub = reward_pb2_grpc.RewardServiceStub(grpc.insecure_channel(address(server)))
    parts = [
        stub.Score(build_request(frames[i : i + 3], PROMPT, range(i, i + 3), None, None, None, 0))
        for i in (0, 3)
    ]
    joined = join_results(parts)
    assert joined.seeds.tolist() == list(range(6))
    assert_same(joined, direct(frames[:6], range(6)))


def test_async_client_equals_the_sync_client(serve):
    server = serve(scorer="mock", max_request_frames=3)
    batch = many_frames(8, side=32)
    with RewardClient(address(server)) as client:
        sync = client.score(batch, PROMPT, range(8), noise_samples=2)
        sync_info = client.info()

    async def main():
        async with AsyncRewardClient(address(server)) as client:
            await client.wait_ready(10)
            info = await client.info()
            one = await client.score(batch[0], PROMPT, [0], noise_samples=2)
            together = await asyncio.gather(
                client.score(batch, PROMPT, range(8), noise_samples=2),
                client.score(batch[:4], PROMPT, range(4), noise_samples=2),
            )
            return info, one, together

    info, one, (whole, half) = asyncio.run(main())
    assert info == sync_info
    assert_same(whole, sync)
    np.testing.assert_array_equal(half.rewards, sync.rewards[:4])
    np.testing.assert_array_equal(one.rewards, sync.rewards[:1])


def test_async_client_deadline_and_errors(serve, frames):
    server = serve(scorer="mock", mock_latency_ms=1500, max_delay_ms=0)

    async def main():
        async with AsyncRewardClient(address(server), timeout_s=0.3) as client:
            begun = time.monotonic()
            with pytest.raises(grpc.RpcError) as e:
                await client.score(frames[:1], PROMPT, [1])
            assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
            assert time.monotonic() - begun < 2.0
            with pytest.raises(ValueError, match="seeds"):
                await client.score(frames, PROMPT, [1])

    asyncio.run(main())


def test_async_wait_ready_times_out_while_loading():
    release = threading.Event()
    server = RewardServer(
        ServeConfig(port=0, warmup=False), lambda: release.wait(30) and MockScorer()
    )
    server.start()

    async def main():
        async with AsyncRewardClient(address(server)) as client:
            with pytest.raises(TimeoutError, match="NOT_SERVING"):
                await client.wait_ready(0.5)
            release.set()
            await client.wait_ready(10)

    try:
        asyncio.run(main())
    finally:
        release.set()
        server.stop(0)


def test_reward_variants_pass_through_and_split(serve):
    """variant/negative_prompt reach the server; rec_negative is joined in order like the rest."""
    server = serve(scorer="mock", max_request_frames=3)
    batch = many_frames(7, side=16)
    with RewardClient(address(server)) as client:
        paper = client.score(batch, PROMPT, range(7))
        rec = client.score(batch, PROMPT, range(7), variant="rec")
        contrastive = client.score(
            batch, PROMPT, range(7), variant="contrastive", negative_prompt="a person falling"
        )
        with pytest.raises(grpc.RpcError) as e:
            client.score(batch, PROMPT, range(7), variant="contrastive")
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert paper.rec_negative.shape == (0,) and rec.rec_negative.shape == (0,)
    symlog = lambda x: np.sign(x) * np.log1p(np.abs(x))  # noqa: E731
    np.testing.assert_allclose(rec.rewards, symlog(200 * paper.rec), rtol=1e-5)
    assert contrastive.rec_negative.shape == (7,)
    np.testing.assert_allclose(contrastive.rec, paper.rec, rtol=1e-6)
    np.testing.assert_allclose(
        contrastive.rewards, symlog(200 * (contrastive.rec - contrastive.rec_negative)), rtol=1e-4
    )


class FailingScorer(CountingScorer):
    """Stands in for a scorer with a deterministic bug: counts each call, then raises."""

    def score(self, jobs):
        super().score(jobs)
        raise RuntimeError("a deterministic scorer bug")


def test_a_server_failure_is_not_retried_and_retry_false_fails_fast(serve, frames):
    """One retry layer, transient codes only: INTERNAL reaches the caller after ONE call; with
    `retry=False` (the actor's client) a call to nothing fails at once with UNAVAILABLE
    instead of waiting for a server."""
    scorer = FailingScorer()
    server = serve(scorer_factory=lambda: scorer)
    with RewardClient(address(server), timeout_s=10) as client:
        with pytest.raises(grpc.RpcError) as e:
            client.score(frames[:1], PROMPT, [1])
    assert e.value.code() not in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.OK)
    assert scorer.requests == 1
    dead = f"127.0.0.1:{server.port}"
    server.stop(0)
    with RewardClient(dead, timeout_s=30, retry=False) as client:
        with pytest.raises(grpc.RpcError) as e:
            client.score(frames[:1], PROMPT, [1])
    assert e.value.code() == grpc.StatusCode.UNAVAILABLE  # not DEADLINE_EXCEEDED: no waiting
