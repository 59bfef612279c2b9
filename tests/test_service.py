"""The gRPC reward server on port 0, exercised through real gRPC calls over loopback."""

from __future__ import annotations

import threading

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from tadpole.client import RewardClient
from tadpole.protos import reward_pb2, reward_pb2_grpc
from tadpole.server.mock import MockScorer

PROMPT = "a person standing"


def stub_for(server) -> reward_pb2_grpc.RewardServiceStub:
    channel = grpc.insecure_channel(f"127.0.0.1:{server.port}")
    return reward_pb2_grpc.RewardServiceStub(channel)


def request(batch: np.ndarray, **kw) -> reward_pb2.ScoreRequest:
    fields = {"prompt": PROMPT, "frames": batch.tobytes(), "shape": list(batch.shape)}
    fields.update(kw)
    return reward_pb2.ScoreRequest(**fields)


def test_score_over_grpc_matches_in_process_scoring(serve, frames):
    server = serve(scorer="mock")
    with RewardClient(f"127.0.0.1:{server.port}") as client:
        result = client.score(frames, PROMPT, seeds=range(8))
    from tadpole.server.scorer import ScoreJob

    direct = MockScorer().score([ScoreJob(frames, PROMPT, np.arange(8, dtype=np.uint64))])[0]
    np.testing.assert_allclose(result.rewards, direct.reward, rtol=1e-6)
    np.testing.assert_allclose(result.align, direct.align, rtol=1e-6)
    np.testing.assert_allclose(result.rec, direct.rec, rtol=1e-6)
    assert result.seeds.tolist() == list(range(8))


def test_batch_invariance_through_the_server_on_the_tiny_model(serve, tiny_model, frames):
    """N frames in one request equal N requests of one frame with the same seeds."""
    server = serve(scorer="diffusion", model=tiny_model, device="cpu", max_delay_ms=20)
    seeds = list(range(40, 48))
    with RewardClient(f"127.0.0.1:{server.port}") as client:
        together = client.score(frames, PROMPT, seeds)
        results: dict[int, float] = {}

        def one(i):
            results[i] = float(client.score(frames[i], PROMPT, [seeds[i]]).rewards[0])

        threads = [threading.Thread(target=one, args=(i,)) for i in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    singles = np.array([results[i] for i in range(8)])
    np.testing.assert_allclose(singles, together.rewards, atol=1e-5, rtol=0)


def test_server_draws_seeds_when_none_are_sent_and_they_reproduce(serve, frames):
    server = serve(scorer="mock")
    with RewardClient(f"127.0.0.1:{server.port}") as client:
        first = client.score(frames[:3], PROMPT)
        again = client.score(frames[:3], PROMPT, seeds=first.seeds)
    assert len(set(first.seeds.tolist())) == 3
    np.testing.assert_array_equal(first.rewards, again.rewards)


def test_request_parameters_are_honoured(serve, frames):
    server = serve(scorer="mock")
    with RewardClient(f"127.0.0.1:{server.port}") as client:
        base = client.score(frames[:2], PROMPT, [1, 2], noise_range=(450, 451))
        no_rec = client.score(frames[:2], PROMPT, [1, 2], noise_range=(450, 451), w_rec=0.0)
        k4 = client.score(frames[:2], PROMPT, [1, 2], noise_samples=4)
    assert base.timesteps.tolist() == [450, 450]
    np.testing.assert_allclose(
        no_rec.rewards, np.sign(base.align) * np.log1p(2000 * np.abs(base.align)), rtol=1e-5
    )
    assert not np.allclose(k4.rewards, base.rewards)


def test_get_info_reports_model_defaults_and_limits(serve):
    server = serve(scorer="mock", max_batch=7, max_request_frames=9)
    info = stub_for(server).GetInfo(reward_pb2.GetInfoRequest(), timeout=5)
    assert info.scorer == "mock" and info.version
    assert (info.w_align, info.w_rec) == (2000.0, 200.0)
    assert (info.noise_range.low, info.noise_range.high) == (400, 500)
    assert info.limits.max_batch == 7 and info.limits.max_request_frames == 9


BAD_REQUESTS = {
    "wrong shape rank": dict(shape=[8, 64, 64]),
    "wrong channel count": dict(shape=[8, 64, 64, 4]),
    "byte count": dict(frames=b"\x00" * 100),
    "empty batch": dict(frames=b"", shape=[0, 64, 64, 3]),
    "seeds mismatch": dict(seeds=[1, 2, 3]),
    "empty prompt": dict(prompt=""),
    "blank prompt": dict(prompt="   "),
    "over-long prompt": dict(prompt="a" * 513),
    "noise range reversed": dict(noise_range=reward_pb2.NoiseRange(low=500, high=400)),
    "noise range too high": dict(noise_range=reward_pb2.NoiseRange(low=900, high=1001)),
    "negative weight": dict(w_align=-1.0),
    "infinite weight": dict(w_rec=float("inf")),
    "too many noise samples": dict(noise_samples=17),
    "too many frames": dict(shape=[300, 1, 1, 3], frames=b"\x00" * 900),
    "frame too large": dict(shape=[1, 4096, 1, 3], frames=b"\x00" * 4096 * 3),
}


def test_every_bad_input_is_invalid_argument_while_a_good_request_succeeds(serve, frames):
    from test_server_limits import GatedScorer

    scorer = GatedScorer()
    server = serve(scorer_factory=lambda: scorer, max_delay_ms=1)
    stub = stub_for(server)
    good: dict = {}

    def good_call():
        good["response"] = stub.Score(request(frames, seeds=list(range(8))), timeout=120)

    thread = threading.Thread(target=good_call)
    thread.start()
    assert scorer.entered.wait(60)  # the good request is in the model now
    for name, fields in BAD_REQUESTS.items():
        with pytest.raises(grpc.RpcError) as e:
            stub.Score(request(frames, **fields), timeout=10)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, name
        details = e.value.details()
        assert details and "\n" not in details and "Traceback" not in details, name
    scorer.gate.set()
    thread.join(60)
    assert len(good["response"].rewards) == 8
    # ... and the server still serves.
    assert len(stub.Score(request(frames[:1]), timeout=10).rewards) == 1


def test_invalid_argument_reasons_are_specific(serve, frames):
    stub = stub_for(serve(scorer="mock"))
    with pytest.raises(grpc.RpcError) as e:
        stub.Score(request(frames, seeds=[1, 2, 3]), timeout=5)
    assert e.value.details() == "3 seeds for 8 frames: send none or one per frame"
    with pytest.raises(grpc.RpcError) as e:
        stub.Score(request(frames, shape=[8, 64, 64, 4]), timeout=5)
    assert "3 channels" in e.value.details()


def test_oversized_message_is_refused_by_the_size_limit(serve):
    server = serve(scorer="mock", max_message_mb=0.25)
    big = np.zeros((1, 400, 400, 3), np.uint8)  # 480 KB > 256 KiB
    with pytest.raises(grpc.RpcError) as e:
        stub_for(server).Score(request(big), timeout=5)
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED


def test_health_is_serving_only_after_the_model_is_loaded(serve, frames):
    release = threading.Event()

    def slow_factory():
        release.wait(30)
        return MockScorer()

    server = serve(scorer_factory=slow_factory, wait=False)
    channel = grpc.insecure_channel(f"127.0.0.1:{server.port}")
    health = health_pb2_grpc.HealthStub(channel)
    for service in ("", "tadpole.v1.RewardService"):
        status = health.Check(health_pb2.HealthCheckRequest(service=service), timeout=5)
        assert status.status == health_pb2.HealthCheckResponse.NOT_SERVING
    with pytest.raises(grpc.RpcError) as e:
        reward_pb2_grpc.RewardServiceStub(channel).Score(request(frames), timeout=5)
    assert e.value.code() == grpc.StatusCode.UNAVAILABLE
    release.set()
    server.wait_ready(30)
    status = health.Check(health_pb2.HealthCheckRequest(service=""), timeout=5)
    assert status.status == health_pb2.HealthCheckResponse.SERVING


def test_expired_deadline_is_answered_and_the_work_dropped(serve, frames):
    from test_server_limits import GatedScorer

    scorer = GatedScorer()
    server = serve(scorer_factory=lambda: scorer, max_batch=1, max_delay_ms=0)
    stub = stub_for(server)
    blocker = stub.Score.future(request(frames[:1]), timeout=120)
    assert scorer.entered.wait(60)
    with pytest.raises(grpc.RpcError) as e:
        stub.Score(request(frames[:1], prompt="expired"), timeout=0.1)
    assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    scorer.gate.set()
    blocker.result()
    stub.Score(request(frames[:1], prompt="after"), timeout=60)  # queued behind the expired one
    prompts = [job[2] for call in scorer.calls for job in call]
    assert prompts == [PROMPT, "after"]  # the expired request was never computed


def test_full_queue_is_resource_exhausted(serve, frames):
    from test_server_limits import GatedScorer, wait_until

    scorer = GatedScorer()
    server = serve(scorer_factory=lambda: scorer, max_batch=1, max_delay_ms=0, max_queue=1)
    stub = stub_for(server)
    running = stub.Score.future(request(frames[:1]), timeout=120)
    assert scorer.entered.wait(60)
    queued = stub.Score.future(request(frames[:1]), timeout=120)
    wait_until(lambda: server.core.batcher.depth == 1, "the second request is queued")
    with pytest.raises(grpc.RpcError) as e:
        stub.Score(request(frames[:1]), timeout=30)
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert "queue full" in e.value.details()
    scorer.gate.set()
    assert len(running.result().rewards) == 1 and len(queued.result().rewards) == 1


def test_concurrent_requests_are_batched(serve, frames):
    server = serve(scorer="mock", mock_latency_ms=50, max_batch=32, max_delay_ms=20)
    stub = stub_for(server)
    calls = [stub.Score.future(request(frames[:1], seeds=[i]), timeout=30) for i in range(16)]
    assert all(len(c.result().rewards) == 1 for c in calls)
    assert max(server.core.batcher.stats.batch_units) > 1


def test_reflection_lists_the_services(serve):
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    server = serve(scorer="mock")
    channel = grpc.insecure_channel(f"127.0.0.1:{server.port}")
    stub = reflection_pb2_grpc.ServerReflectionStub(channel)
    responses = stub.ServerReflectionInfo(
        iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=5
    )
    names = {s.name for r in responses for s in r.list_services_response.service}
    assert {"tadpole.v1.RewardService", "grpc.health.v1.Health"} <= names


def test_tadpole_serve_also_streams_video_rewards_on_the_same_port(serve):
    """`--video-scorer mock`: the video service is on the reward server's port, and its
    health turns SERVING with the rest; a client session gets one reward per step."""
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from tadpole.client import RewardClient

    server = serve(video_scorer="mock")
    frames = np.random.default_rng(1).integers(0, 256, (6, 32, 32, 3), dtype=np.uint8)
    with RewardClient(f"127.0.0.1:{server.port}", timeout_s=30) as client:
        health = health_pb2_grpc.HealthStub(client.channel)
        status = health.Check(
            health_pb2.HealthCheckRequest(service="tadpole.v1.VideoRewardService"), timeout=5
        )
        assert status.status == health_pb2.HealthCheckResponse.SERVING
        with client.video_session("a dog walking", 4, 2, episode_length=6, seed=3) as session:
            finals = [f for frame in frames for f in session.send(frame)]
            finals += session.end()
        rewards = session.rewards()
    assert sorted(step for step, _ in finals) == list(range(6))
    assert rewards.shape == (6,) and np.isfinite(rewards).all()
    again = serve(video_scorer="off")
    with grpc.insecure_channel(f"127.0.0.1:{again.port}") as channel:
        status = health_pb2_grpc.HealthStub(channel).Check(
            health_pb2.HealthCheckRequest(service="tadpole.v1.VideoRewardService"), timeout=5
        )
    assert status.status == health_pb2.HealthCheckResponse.NOT_SERVING
