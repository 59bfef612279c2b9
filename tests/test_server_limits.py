"""The reward server against hostile or heavy clients (issue #14): each test here failed on
the server before the fix, as its docstring says. Real gRPC over loopback; a gated mock
scorer (`GatedScorer`, the mock scorer behind an event) orders what must be ordered."""

from __future__ import annotations

import dataclasses
import threading
import time

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from tadpole.protos import reward_pb2, reward_pb2_grpc, video_pb2, video_pb2_grpc
from tadpole.server.mock import MockScorer

PROMPT = "a person standing"
SCORE = "/tadpole.v1.RewardService/Score"


class GatedScorer(MockScorer):
    """The mock scorer, holding each model call until `gate` opens; records every call."""

    def __init__(self, model: str = "mock"):
        super().__init__()
        self.info = dataclasses.replace(self.info, model=model)
        self.gate = threading.Event()
        self.calls: list[list[tuple[int, int, str]]] = []
        """Per model call: (frames, noise_samples, prompt) of each job in it."""
        self.entered = threading.Event()

    def score(self, jobs):
        self.calls.append([(j.n, j.noise_samples, j.prompt) for j in jobs])
        self.entered.set()
        assert self.gate.wait(120), "the test never opened the gate"
        return super().score(jobs)

    def units(self) -> list[int]:
        return [sum(n * k for n, k, _ in call) for call in self.calls]


def wait_until(condition, what: str, limit_s: float = 60.0) -> None:
    """Block until `condition()` holds (it observes state another thread changes)."""
    until = time.monotonic() + limit_s
    while not condition():
        assert time.monotonic() < until, f"never happened: {what}"
        time.sleep(0.005)


def request(batch: np.ndarray, **kw) -> reward_pb2.ScoreRequest:
    fields = {"prompt": PROMPT, "frames": batch.tobytes(), "shape": list(batch.shape)}
    fields.update(kw)
    return reward_pb2.ScoreRequest(**fields)


def channel_for(server) -> grpc.Channel:
    return grpc.insecure_channel(f"127.0.0.1:{server.port}")


def health_status(channel: grpc.Channel, service: str = "") -> int:
    stub = health_pb2_grpc.HealthStub(channel)
    return stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=30).status


# -- 2: unparseable messages ----------------------------------------------------------------


def test_unparseable_messages_are_invalid_argument_in_one_line(serve):
    """Before: INTERNAL with a logged traceback (and ~19 KB leaked per message, see
    `tadpole bench soak` / the garbage figures in the README)."""
    server = serve(scorer="mock")
    channel = channel_for(server)
    raw = channel.unary_unary(SCORE, response_deserializer=reward_pb2.ScoreResponse.FromString)
    for garbage in (b"\xff", b"\x0a\xff\xff\xff\xff", b"\x12" * 50):
        with pytest.raises(grpc.RpcError) as e:
            raw(garbage, timeout=30)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "not a valid protobuf message" in e.value.details()
        assert "\n" not in e.value.details()
    health_raw = channel.unary_unary(
        "/grpc.health.v1.Health/Check",
        response_deserializer=health_pb2.HealthCheckResponse.FromString,
    )
    with pytest.raises(grpc.RpcError) as e:
        health_raw(b"\xff", timeout=30)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert health_status(channel) == health_pb2.HealthCheckResponse.SERVING


# -- 8: details are cut ---------------------------------------------------------------------


def test_a_refusal_that_echoes_huge_input_is_cut_to_one_short_line(serve, frames):
    """Before: the 20,000-character variant came back in the details, the trailers passed
    16 KB, and the client saw RESOURCE_EXHAUSTED instead of the refusal."""
    server = serve(scorer="mock")
    stub = reward_pb2_grpc.RewardServiceStub(channel_for(server))
    with pytest.raises(grpc.RpcError) as e:
        stub.Score(request(frames[:1], variant="x" * 20_000), timeout=30)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    details = e.value.details()
    assert details.startswith("variant must be one of") and len(details) <= 300


# -- 4: overload is refused at once ---------------------------------------------------------


def test_overload_is_refused_at_once_and_health_still_answers(serve, frames):
    """Before: calls past the threads waited in gRPC's queue until their deadline (and
    health with them); now calls past threads - reserve_threads get RESOURCE_EXHAUSTED."""
    scorer = GatedScorer()
    server = serve(
        scorer_factory=lambda: scorer, threads=4, reserve_threads=1, max_batch=1, max_delay_ms=0
    )
    channel = channel_for(server)
    stub = reward_pb2_grpc.RewardServiceStub(channel)
    held = [stub.Score.future(request(frames[:1], seeds=[i]), timeout=120) for i in range(3)]
    wait_until(lambda: server.admission.calls == 3, "three calls hold the scoring slots")
    with pytest.raises(grpc.RpcError) as e:
        stub.Score(request(frames[:1]), timeout=20)
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert "scoring calls are in progress; the limit is 3" in e.value.details()
    assert health_status(channel) == health_pb2.HealthCheckResponse.SERVING
    assert stub.GetInfo(reward_pb2.GetInfoRequest(), timeout=30).scorer == "mock"
    scorer.gate.set()
    assert all(len(f.result().rewards) == 1 for f in held)


# -- 6: bytes in flight are bounded ---------------------------------------------------------


def test_request_bytes_in_flight_are_bounded(serve):
    """Before: only the number of requests was bounded, so memory was queue x message size."""
    scorer = GatedScorer()
    server = serve(scorer_factory=lambda: scorer, max_inflight_mb=0.5, max_message_mb=0.4)
    stub = reward_pb2_grpc.RewardServiceStub(channel_for(server))
    big = np.zeros((1, 300, 300, 3), np.uint8)  # 270 KB: two do not fit in 512 KiB
    first = stub.Score.future(request(big), timeout=120)
    assert scorer.entered.wait(60)
    with pytest.raises(grpc.RpcError) as e:
        stub.Score(request(big), timeout=20)
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert "request bytes are in flight" in e.value.details()
    scorer.gate.set()
    assert len(first.result().rewards) == 1
    assert len(stub.Score(request(big), timeout=60).rewards) == 1  # the bytes were released


# -- 5 and #17.4: a large request in max_batch parts ----------------------------------------


def test_a_large_request_is_cut_into_max_batch_calls_and_a_small_one_runs_between(serve, frames):
    """Before: 16 frames x 4 noise samples went to the model as one 64-draw call past
    --max-batch 4, and a request sent meanwhile waited for all of it."""
    scorer = GatedScorer()
    server = serve(scorer_factory=lambda: scorer, max_batch=4, max_delay_ms=0, settle_ms=None)
    stub = reward_pb2_grpc.RewardServiceStub(channel_for(server))
    many = np.concatenate([frames, frames])  # 16 frames
    big = stub.Score.future(request(many, noise_samples=4, seeds=list(range(16))), timeout=120)
    assert scorer.entered.wait(60)  # the first part is in the model
    small = stub.Score.future(request(frames[:1], prompt="a small one"), timeout=120)
    wait_until(lambda: server.core.batcher.depth == 1, "the small request is queued")
    scorer.gate.set()
    assert len(small.result().rewards) == 1
    rewards = big.result()
    assert max(scorer.units()) <= 4
    assert [p for _, _, p in scorer.calls[1]] == ["a small one"]  # right after the first part
    # ... and the parts give what one call gives: the mock scores each frame alone.
    whole = MockScorer().score(
        [server.core.parse(**plain(request(many, noise_samples=4, seeds=list(range(16)))))]
    )[0]
    np.testing.assert_allclose(rewards.rewards, whole.reward, rtol=1e-6)


def plain(r: reward_pb2.ScoreRequest) -> dict:
    return dict(
        prompt=r.prompt,
        frames=r.frames,
        shape=list(r.shape),
        seeds=list(r.seeds),
        noise_range=None,
        w_align=None,
        w_rec=None,
        noise_samples=r.noise_samples,
    )


def test_a_cancelled_request_computes_no_further_part(serve, frames):
    """Before (#17.4): the server went on computing a request its client had given up on."""
    scorer = GatedScorer()
    server = serve(scorer_factory=lambda: scorer, max_batch=2, max_delay_ms=0, settle_ms=None)
    stub = reward_pb2_grpc.RewardServiceStub(channel_for(server))
    big = stub.Score.future(request(frames, seeds=list(range(8))), timeout=120)  # 4 parts
    assert scorer.entered.wait(60)
    big.cancel()
    wait_until(lambda: server.admission.calls == 0, "the cancelled call ended")
    scorer.gate.set()
    assert len(stub.Score(request(frames[:1], prompt="marker"), timeout=60).rewards) == 1
    assert len(scorer.calls) == 2 and scorer.calls[1][0][2] == "marker"


def test_noise_samples_past_max_batch_are_refused_with_the_limit(serve, frames):
    server = serve(scorer="mock", max_batch=4)
    stub = reward_pb2_grpc.RewardServiceStub(channel_for(server))
    with pytest.raises(grpc.RpcError) as e:
        stub.Score(request(frames[:1], noise_samples=8), timeout=30)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "max_batch of 4" in e.value.details()


# -- deployments and small defects ----------------------------------------------------------


def test_get_info_shows_the_model_id_not_the_host_path(serve, tmp_path):
    folder = tmp_path / "models" / "tiny-sd"
    server = serve(scorer_factory=lambda: GatedScorer(model=str(folder)))
    info = reward_pb2_grpc.RewardServiceStub(channel_for(server)).GetInfo(
        reward_pb2.GetInfoRequest(), timeout=30
    )
    assert info.model == "tiny-sd"
    hub = serve(scorer_factory=lambda: GatedScorer(model="stabilityai/stable-diffusion-2-1-base"))
    info = reward_pb2_grpc.RewardServiceStub(channel_for(hub)).GetInfo(
        reward_pb2.GetInfoRequest(), timeout=30
    )
    assert info.model == "stabilityai/stable-diffusion-2-1-base"


def test_a_port_in_use_is_one_line_naming_the_port(serve):
    from tadpole.server.service import RewardServer, ServeConfig

    taken = serve(scorer="mock").port
    second = RewardServer(ServeConfig(port=taken, warmup=False))
    with pytest.raises(OSError, match=f"port {taken} is in use"):
        second.start()


# -- 3 and 8: video streams -----------------------------------------------------------------


def silent_stream(release: threading.Event, messages=()):
    """A request stream that sends `messages`, then nothing until `release`."""
    yield from messages
    release.wait(120)


def test_streams_without_a_start_message_cannot_hold_the_server(serve, frames):
    """Before: 64 streams that never sent a start message held all 64 threads (Score and
    health timed out), and they did not count against --video-max-sessions."""
    server = serve(
        video_scorer="mock",
        video_max_sessions=2,
        video_start_timeout_s=120,
        threads=6,
        reserve_threads=2,
    )
    channel = channel_for(server)
    video = video_pb2_grpc.VideoRewardServiceStub(channel)
    release = threading.Event()
    try:
        idle = [video.ScoreVideo(silent_stream(release), timeout=120) for _ in range(2)]
        wait_until(lambda: server.admission.calls == 2, "two silent streams are counted")
        with pytest.raises(grpc.RpcError) as e:
            next(video.ScoreVideo(silent_stream(release), timeout=30))
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "video streams are open; the limit is 2" in e.value.details()
        stub = reward_pb2_grpc.RewardServiceStub(channel)
        assert len(stub.Score(request(frames[:1]), timeout=30).rewards) == 1
        assert health_status(channel) == health_pb2.HealthCheckResponse.SERVING
    finally:
        release.set()
    for call in idle:
        with pytest.raises(grpc.RpcError):
            list(call)


def test_a_stream_without_a_start_message_times_out(serve):
    server = serve(video_scorer="mock", video_start_timeout_s=0.3)
    video = video_pb2_grpc.VideoRewardServiceStub(channel_for(server))
    release = threading.Event()
    try:
        with pytest.raises(grpc.RpcError) as e:
            list(video.ScoreVideo(silent_stream(release), timeout=120))
    finally:
        release.set()
    assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert "no start message in 0.3 s" in e.value.details()
    wait_until(lambda: server.admission.calls == 0, "the stream's slot is free again")


def test_a_stream_closed_without_any_message_is_refused(serve):
    """Before: OK with zero responses."""
    server = serve(video_scorer="mock")
    video = video_pb2_grpc.VideoRewardServiceStub(channel_for(server))
    with pytest.raises(grpc.RpcError) as e:
        list(video.ScoreVideo(iter(()), timeout=60))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "closed without a start message" in e.value.details()


def test_an_unparseable_stream_message_is_invalid_argument(serve):
    server = serve(video_scorer="mock")
    channel = channel_for(server)
    raw = channel.stream_stream(
        "/tadpole.v1.VideoRewardService/ScoreVideo",
        response_deserializer=video_pb2.VideoResponse.FromString,
    )
    with pytest.raises(grpc.RpcError) as e:
        list(raw(iter([b"\xff", b"\xff"]), timeout=60))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "not a valid protobuf message" in e.value.details()
