"""Video-TADPoLe: the AnimateDiff scorer on a tiny offline model, the mock, and the streaming
service on a real gRPC server (port 0) built here with `add_video_service`."""

from __future__ import annotations

import threading
import time
from concurrent import futures

import grpc
import numpy as np
import pytest

from tadpole.common.seeds import latent_seed, latent_seeds, session_timestep_seed, window_seed
from tadpole.common.serve_config import ServeConfig
from tadpole.common.status import SessionLimit
from tadpole.protos import video_pb2, video_pb2_grpc
from tadpole.server.reward import combine
from tadpole.server.scorer import NOISE_RANGE_VIDEO
from tadpole.server.video import (
    EncodeJob,
    MockVideoScorer,
    VideoDiffusionScorer,
    VideoJob,
    WindowJob,
    make_tiny_video_model,
    score_clips,
    score_episode,
)
from tadpole.server.video_core import VideoCore
from tadpole.server.video_service import add_video_service
from tadpole.server.video_sessions import SessionParams, SessionStore
from tadpole.server.windows import SlidingWindowReward
from tadpole.video_client import VideoSession, score_clip

PROMPT = "a person walking"


@pytest.fixture(scope="module")
def tiny_video_model(tmp_path_factory, tiny_model) -> str:
    """A tiny AnimateDiff pipeline on the suite's tiny SD model (built once per session)."""
    out = tmp_path_factory.mktemp("models") / "tiny-animatediff"
    return str(make_tiny_video_model(out, base=tiny_model))


@pytest.fixture(scope="module")
def video_scorer(tiny_video_model) -> VideoDiffusionScorer:
    return VideoDiffusionScorer(tiny_video_model, device="cpu")


def episode(t_len: int, seed: int = 0, side: int = 64) -> np.ndarray:
    """A smooth moving-blob "episode" of (T, side, side, 3) uint8 frames."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:side, 0:side]
    base = rng.integers(0, 256, (side, side, 3), dtype=np.uint8)
    frames = []
    for k in range(t_len):
        blob = ((yy - side / 2) ** 2 + (xx - 4 * k - 8) ** 2 < 60)[..., None]
        frames.append(np.where(blob, np.uint8(250), base))
    return np.stack(frames)


@pytest.fixture
def video_server():
    """Start real gRPC servers on port 0 with only the video servicer; stop them after."""
    started = []

    def start(scorer, **overrides) -> tuple[str, VideoCore]:
        config = ServeConfig(**{"max_delay_ms": 1.0, **overrides})
        core = VideoCore(scorer, config)
        server = grpc.server(futures.ThreadPoolExecutor(16))
        add_video_service(server, lambda: core)
        port = server.add_insecure_port("127.0.0.1:0")
        server.start()
        started.append((server, core))
        return f"127.0.0.1:{port}", core

    yield start
    for server, core in started:
        server.stop(0).wait()
        core.close_all()


def wait_for(predicate, timeout: float = 5.0) -> bool:
    until = time.monotonic() + timeout
    while time.monotonic() < until:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


# -- the AnimateDiff scorer on the tiny model -----------------------------------------------------


def test_tiny_video_model_loads_through_the_real_path(video_scorer):
    info = video_scorer.info
    assert (info.kind, info.device, info.dtype, info.resolution) == (
        "video-diffusion",
        "cpu",
        "float32",
        64,
    )
    assert type(video_scorer.unet).__name__ == "UNetMotionModel"
    assert video_scorer.scheduler.config.beta_schedule == "linear"
    assert type(video_scorer.scheduler).__name__ == "DDIMScheduler"
    assert video_scorer.uncond_prompt == "bad quality, worse quality"
    assert video_scorer.max_window == 32
    assert not any(p.requires_grad for p in video_scorer.unet.parameters())


def test_base_pipeline_plus_motion_adapter_is_the_same_model(
    tiny_model, tiny_video_model, video_scorer
):
    """A base SD folder + a MotionAdapter folder loads to the AnimateDiff pipeline's model."""
    base = tiny_model
    joined = VideoDiffusionScorer(
        base, motion_adapter=f"{tiny_video_model}/motion_adapter", device="cpu"
    )
    whole = video_scorer
    frames = episode(4)
    job = VideoJob(frames, latent_seeds(3, 0, 4), PROMPT, 11)
    a, b = score_clips(joined, [job])[0], score_clips(whole, [job])[0]
    np.testing.assert_array_equal(a.reward, b.reward)
    with pytest.raises(ValueError, match="already an AnimateDiff pipeline"):
        VideoDiffusionScorer(tiny_video_model, motion_adapter=base, device="cpu")


def test_a_window_is_scored_as_a_video_with_one_noise_level(video_scorer):
    """Frames of a window see each other (motion modules), and share one noise level."""
    frames = episode(4)
    job = VideoJob(frames, latent_seeds(1, 0, 4), PROMPT, 5)
    terms = score_clips(video_scorer, [job])[0]
    assert terms.align.shape == (4,) and np.all(terms.align >= 0)
    assert len(set(terms.timesteps.tolist())) == 1
    assert NOISE_RANGE_VIDEO[0] <= terms.timesteps[0] < NOISE_RANGE_VIDEO[1]
    np.testing.assert_allclose(
        terms.reward, combine_np(terms.align, terms.rec), rtol=1e-5, atol=1e-6
    )
    changed = frames.copy()
    changed[3] = 255 - changed[3]  # only the last frame differs
    other = score_clips(video_scorer, [VideoJob(changed, job.frame_seeds, PROMPT, 5)])[0]
    assert not np.allclose(other.align[:3], terms.align[:3], rtol=1e-4, atol=0)


def combine_np(align, rec):
    import torch

    return combine(torch.as_tensor(align), torch.as_tensor(rec)).numpy()


def test_windows_batched_together_equal_windows_alone(video_scorer):
    """Windows of mixed lengths and prompts in one call: nobody's terms change."""
    frames = episode(8)
    latents = video_scorer.encode([EncodeJob(frames, latent_seeds(2, 0, 8))])[0]
    jobs = [
        WindowJob(latents[0:4], PROMPT, 1),
        WindowJob(latents[2:6], "a dog walking", 2),
        WindowJob(latents[5:7], PROMPT, 3, noise_range=(500, 501), w_rec=0.0),
    ]
    together = video_scorer.score(jobs)
    for job, terms in zip(jobs, together, strict=True):
        alone = video_scorer.score([job])[0]
        np.testing.assert_allclose(terms.reward, alone.reward, atol=1e-5, rtol=0)
        assert terms.reward.shape == (job.n,)
    assert together[2].timesteps.tolist() == [500, 500]


def test_each_frame_encoded_once_equals_reencoding_every_window(video_scorer):
    frames = episode(7)
    cached = score_episode(video_scorer, frames, PROMPT, 4, 2, seed=7)
    naive = score_episode(video_scorer, frames, PROMPT, 4, 2, seed=7, reencode=True)
    np.testing.assert_allclose(cached.rewards, naive.rewards, atol=1e-5, rtol=0)
    assert [(w.start, w.stop) for w in cached.windows] == [(0, 4), (2, 6), (3, 7)]
    other_seed = score_episode(video_scorer, frames, PROMPT, 4, 2, seed=8)
    assert not np.allclose(cached.rewards, other_seed.rewards)


def test_n1_reduces_to_per_frame_scoring(video_scorer):
    """n = 1: each step's reward is its frame scored as a one-frame window, terms and all."""
    frames = episode(3)
    seed = 42
    windowed = score_episode(video_scorer, frames, PROMPT, 1, 1, seed=seed)
    for k in range(3):
        job = VideoJob(
            frames[k : k + 1],
            latent_seeds(seed, k, k + 1),
            PROMPT,
            window_seed(seed, k + 1),
            timestep_seeds=np.array([session_timestep_seed(seed)], np.uint64),  # t per episode
        )
        one = score_clips(video_scorer, [job])[0]
        assert windowed.rewards[k] == pytest.approx(float(one.reward[0]), abs=1e-5)
        assert float(one.reward[0]) == pytest.approx(
            float(combine_np(one.align, one.rec)[0]), abs=1e-5
        )


def test_mock_video_scorer_follows_content_motion_and_prompt():
    mock = MockVideoScorer()
    frames = episode(6)
    a = score_episode(mock, frames, PROMPT, 4, 2, seed=1)
    np.testing.assert_array_equal(
        a.rewards, score_episode(mock, frames, PROMPT, 4, 2, seed=1).rewards
    )
    assert not np.allclose(a.rewards, score_episode(mock, frames, "a dog", 4, 2, seed=1).rewards)
    # the same frames in another order: same content per frame, other motion
    swapped = frames[[0, 2, 1, 3, 5, 4]]
    b = score_episode(mock, swapped, PROMPT, 4, 2, seed=1)
    assert not np.allclose(a.rewards[[0, 2, 1, 3, 5, 4]], b.rewards)
    # n = 1 has no motion: reordering frames just reorders their windows' content
    one = score_episode(mock, frames, PROMPT, 1, 1, seed=1)
    assert np.all(np.isfinite(one.rewards)) and one.rewards.shape == (6,)


# -- streaming over gRPC --------------------------------------------------------------------------


@pytest.mark.parametrize("n,stride,t_len", [(1, 1, 3), (2, 1, 4), (4, 2, 7), (8, 4, 9), (8, 2, 5)])
def test_streamed_rewards_equal_offline_windowed_scoring(
    video_server, video_scorer, n, stride, t_len
):
    """Each frame sent once, cached latents: the same rewards as re-encoding every window."""
    address, core = video_server(video_scorer)
    frames = episode(t_len, seed=n)
    offline = score_episode(video_scorer, frames, PROMPT, n, stride, seed=123, reencode=True)
    with VideoSession(address, PROMPT, n, stride, seed=123) as s:
        finals = []
        for frame in frames:
            finals += s.send(frame)
        finals += s.end(timeout_s=60)
        assert s.seed == 123 and s.done
    assert [k for k, _ in finals] == list(range(t_len))
    np.testing.assert_allclose([r for _, r in finals], offline.rewards, atol=1e-5, rtol=0)
    assert core.stats.frames_received == t_len and core.stats.frames_encoded == t_len
    assert core.stats.windows_scored == len(offline.windows)
    clip = score_clip(address, frames, PROMPT, n, stride, seed=123)
    np.testing.assert_allclose(clip.rewards, offline.rewards, atol=1e-5, rtol=0)
    assert clip.windows == len(offline.windows) and clip.seed == 123
    assert wait_for(lambda: len(core.sessions) == 0)


def test_each_frame_is_answered_with_the_steps_final_as_of_it(video_server):
    """With wait=True, frame k's answer holds exactly what the aggregator finalises then."""
    address, _ = video_server(MockVideoScorer())
    n, stride, t_len = 4, 2, 11
    frames = episode(t_len)
    for known in (None, t_len):
        ref = SlidingWindowReward(n, stride, known, alignment="step")  # a stream's default
        with VideoSession(address, PROMPT, n, stride, seed=5, episode_length=known) as s:
            for frame in frames:
                got = s.send(frame, wait=True)
                for w in ref.add_frame():
                    ref.add_terms(w, np.zeros(w.length), np.zeros(w.length))
                assert [k for k, _ in got] == [k for k, _ in ref.take_final()]
            rest = s.end()
            for w in ref.end():
                ref.add_terms(w, np.zeros(w.length), np.zeros(w.length))
            assert [k for k, _ in rest] == [k for k, _ in ref.take_final()]
            assert s.rewards().shape == (t_len,)
        if known:
            assert rest == []  # the known length finished the episode at its last frame


def test_concurrent_sessions_share_the_model_and_stay_exact(video_server):
    address, core = video_server(MockVideoScorer(latency_s=0.01), max_delay_ms=5.0)
    results: dict[int, np.ndarray] = {}

    def run(i: int) -> None:
        frames = episode(12, seed=i)
        with VideoSession(address, PROMPT, 4, 1 + i % 4, seed=i) as s:
            for frame in frames:
                s.send(frame)
            s.end(timeout_s=30)
            results[i] = s.rewards()

    threads = [threading.Thread(target=run, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    mock = MockVideoScorer()
    for i in range(6):
        offline = score_episode(mock, episode(12, seed=i), PROMPT, 4, 1 + i % 4, seed=i)
        np.testing.assert_allclose(results[i], offline.rewards, atol=1e-6)
    assert core.windows.stats.batches < core.stats.windows_scored  # windows were batched


def test_server_draws_a_seed_and_it_reproduces(video_server):
    address, _ = video_server(MockVideoScorer())
    frames = episode(6)
    with VideoSession(address, PROMPT, 2, 1) as s:
        for f in frames:
            s.send(f)
        s.end()
        first, seed = s.rewards(), s.seed
    with VideoSession(address, PROMPT, 2, 1, seed=seed, max_in_flight=1) as s:
        for f in frames:
            s.send(f)
        s.end()
        np.testing.assert_array_equal(s.rewards(), first)
    assert wait_for(lambda: not any(t.name == "tadpole-video-inbox" for t in threading.enumerate()))


# -- session limits, disconnects, idle time -------------------------------------------------------


def test_session_limit_refuses_then_frees(video_server):
    address, core = video_server(MockVideoScorer(), video_max_sessions=2)
    a = VideoSession(address, PROMPT, 2, 1)
    b = VideoSession(address, PROMPT, 2, 1)
    assert a.seed and b.seed  # both started
    with VideoSession(address, PROMPT, 2, 1) as c:
        with pytest.raises(grpc.RpcError) as e:
            _ = c.started
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert "limit is 2" in e.value.details()
    a.send(episode(1)[0])
    a.end()
    a.close()
    assert wait_for(lambda: len(core.sessions) == 1)
    with VideoSession(address, PROMPT, 2, 1) as d:
        assert d.seed
    b.close()


def test_client_disconnect_mid_episode_frees_the_session(video_server):
    address, core = video_server(MockVideoScorer())
    s = VideoSession(address, PROMPT, 4, 2)
    for frame in episode(5):
        s.send(frame, wait=True)
    assert len(core.sessions) == 1
    s.close()  # cancels the stream mid-episode
    assert wait_for(lambda: len(core.sessions) == 0)
    assert wait_for(lambda: not any(t.name == "tadpole-video-inbox" for t in threading.enumerate()))
    with VideoSession(address, PROMPT, 4, 2) as again:  # the server is fine
        again.send(episode(1)[0])
        assert len(again.end()) == 1


def test_idle_session_is_dropped_with_a_clear_status(video_server):
    address, core = video_server(MockVideoScorer(), video_idle_timeout_s=0.3)
    with VideoSession(address, PROMPT, 2, 1) as s:
        s.send(episode(1)[0], wait=True)
        assert len(core.sessions) == 1
        time.sleep(0.6)
        with pytest.raises(grpc.RpcError) as e:
            s.send(episode(1)[0], wait=True)
    assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert "idle" in e.value.details()
    assert wait_for(lambda: len(core.sessions) == 0)


def test_session_store_bounds_and_reaps_with_a_clock():
    now = [0.0]
    store = SessionStore(2, idle_timeout_s=10.0, clock=lambda: now[0])
    params = SessionParams(PROMPT, 2, 1, 0, None, NOISE_RANGE_VIDEO, 2000.0, 200.0)
    cancelled = []
    a = store.open(params, cancel=lambda: cancelled.append("a"))
    store.open(params, cancel=lambda: cancelled.append("b"))
    with pytest.raises(SessionLimit, match="limit is 2"):
        store.open(params)
    now[0] = 5.0
    store.touch(a)
    now[0] = 12.0  # b idle for 12 s, a for 7 s
    c = store.open(params)
    assert cancelled == ["b"] and len(store) == 2 and store.expired == 1
    assert store.close(c) and not store.close(c)


# -- bad input ------------------------------------------------------------------------------------


def start_msg(**kw) -> video_pb2.VideoRequest:
    fields = {"prompt": PROMPT, "window": 4, "stride": 2, **kw}
    return video_pb2.VideoRequest(start=video_pb2.VideoStart(**fields))


def frame_msg(frame: np.ndarray, shape=None) -> video_pb2.VideoRequest:
    return video_pb2.VideoRequest(
        frame=video_pb2.VideoFrame(frame=frame.tobytes(), shape=list(shape or frame.shape))
    )


END = video_pb2.VideoRequest(end=video_pb2.VideoEnd())
F64 = episode(1)[0]
F32 = episode(1, side=32)[0]

BAD_STREAMS = {
    "n zero": ([start_msg(window=0)], "window n must be in [1, 16], got 0"),
    "n too large": ([start_msg(window=17, stride=1)], "window n must be in [1, 16], got 17"),
    "stride zero": ([start_msg(stride=0)], "stride must be in [1, n=4]"),
    "stride above n": ([start_msg(stride=5)], "stride must be in [1, n=4]"),
    "empty prompt": ([start_msg(prompt=" ")], "prompt is empty"),
    "noise range": (
        [start_msg(noise_range={"low": 600, "high": 500})],
        "noise_range [600, 500)",
    ),
    "negative weight": ([start_msg(w_align=-1.0)], "w_align must be finite"),
    "episode too long": ([start_msg(episode_length=10**6)], "exceeds the limit"),
    "frame first": ([frame_msg(F64)], "first message must be a start"),
    "second start": ([start_msg(), start_msg()], "start may only be the first"),
    "frame size changes mid-stream": (
        [start_msg(), frame_msg(F64), frame_msg(F64), frame_msg(F32)],
        "frame 2 is 32x32; this session's frames are 64x64",
    ),
    "four channels": (
        [start_msg(), frame_msg(np.zeros((8, 8, 4), np.uint8))],
        "frame 0: frames must have 3 channels",
    ),
    "byte count": ([start_msg(), frame_msg(F64[:10], shape=F64.shape)], "frame 0: frames has"),
    "shape rank": ([start_msg(), frame_msg(F64, shape=[64, 64 * 3])], "shape must be (H, W, 3)"),
    "past episode_length": (
        [start_msg(episode_length=1), frame_msg(F64), frame_msg(F64)],
        "frame 1 is one too many: episode_length is 1",
    ),
    "end before episode_length": (
        [start_msg(episode_length=3), frame_msg(F64), END],
        "ended after 1 frames but episode_length is 3",
    ),
    "no end message": ([start_msg(), frame_msg(F64)], "the stream closed before an end message"),
    "a parameter in params and in its older field": (
        [start_msg(w_align=1.0, params={"w_align": 2.0})],
        "w_align is set both in params and in the older field",
    ),
    "contrastive without a negative prompt": (
        [start_msg(params={"variant": "contrastive"})],
        "the contrastive variant needs a negative_prompt",
    ),
    "unknown variant": ([start_msg(params={"variant": "best"})], "variant must be one of"),
    "noise samples": ([start_msg(params={"noise_samples": 99})], "noise_samples must be in"),
    "unknown alignment": ([start_msg(alignment="end")], "alignment must be one of reset, step"),
}


@pytest.mark.parametrize("name", list(BAD_STREAMS))
def test_bad_input_is_invalid_argument_and_harms_no_other_session(video_server, name):
    address, core = video_server(MockVideoScorer())
    messages, reason = BAD_STREAMS[name]
    good = VideoSession(address, PROMPT, 2, 1, seed=9)
    frames = episode(5)
    for f in frames[:3]:
        good.send(f)
    with grpc.insecure_channel(address) as channel:
        stub = video_pb2_grpc.VideoRewardServiceStub(channel)
        with pytest.raises(grpc.RpcError) as e:
            for _ in stub.ScoreVideo(iter(messages), timeout=10):
                pass
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, e.value.details()
    assert reason in e.value.details()
    assert "\n" not in e.value.details()
    for f in frames[3:]:
        good.send(f)
    good.end()
    expect = score_episode(MockVideoScorer(), frames, PROMPT, 2, 1, seed=9).rewards
    np.testing.assert_allclose(good.rewards(), expect, atol=1e-6)
    good.close()
    assert wait_for(lambda: len(core.sessions) == 0)


def test_score_clip_bad_input(video_server):
    address, _ = video_server(MockVideoScorer(), video_max_clip_frames=4)
    with pytest.raises(grpc.RpcError) as e:
        score_clip(address, episode(5), PROMPT, 2, 1)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "5 frames in one request; the limit is 4" in e.value.details()
    with pytest.raises(grpc.RpcError) as e:
        score_clip(address, episode(3), PROMPT, 2, 3)
    assert "stride must be in [1, n=2]" in e.value.details()


def test_warmup_and_info():
    core = VideoCore(MockVideoScorer(), ServeConfig(video_max_window=64))
    try:
        core.warmup()
        assert core.info.kind == "video-mock" and core.max_window == 32  # the model's limit
    finally:
        core.close_all()


def test_not_ready_is_unavailable():
    server = grpc.server(futures.ThreadPoolExecutor(4))
    add_video_service(server, lambda: None)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    try:
        with VideoSession(f"127.0.0.1:{port}", PROMPT, 2, 1) as s:
            with pytest.raises(grpc.RpcError) as e:
                _ = s.started
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE
    finally:
        server.stop(0)


def test_frame_seeds_are_per_frame_and_per_window():
    assert latent_seed(1, 0) != latent_seed(1, 1) != latent_seed(2, 1)
    assert window_seed(1, 4) != latent_seed(1, 4)
    assert latent_seeds(1, 2, 5).tolist() == [latent_seed(1, k) for k in (2, 3, 4)]


# -- every reward variant, noise samples and the authors' alignment, through one core ----------

SESSION_CASES = [
    {"variant": "contrastive", "negative_prompt": "a dog sitting", "noise_samples": 2},
    {"variant": "rec", "alignment": "reset"},
    {"variant": "paper", "noise_samples": 3, "alignment": "reset"},
    {"variant": "paper", "normalization": "symexp"},  # the pointwise f reaches every window
]


@pytest.mark.parametrize("case", SESSION_CASES)
def test_a_session_takes_every_variant_noise_samples_and_an_alignment(video_server, case):
    """RewardParams and alignment in the start reach every window: the stream equals
    score_episode and ScoreClip with the same parameters; "reset" gives T rewards for o_0..o_T."""
    from tadpole.protos import reward_pb2

    address, _ = video_server(MockVideoScorer())
    frames = episode(7)
    alignment = case.get("alignment", "step")
    reward = {k: v for k, v in case.items() if k != "alignment"}
    params = reward_pb2.RewardParams(**reward)
    messages = [start_msg(seed=3, params=params, alignment=case.get("alignment", ""))]
    messages += [frame_msg(f) for f in frames] + [END]
    with grpc.insecure_channel(address) as channel:
        stub = video_pb2_grpc.VideoRewardServiceStub(channel)
        responses = list(stub.ScoreVideo(iter(messages), timeout=30))
        clip = stub.ScoreClip(
            video_pb2.ScoreClipRequest(
                prompt=PROMPT,
                frames=frames.tobytes(),
                shape=list(frames.shape),
                window=4,
                stride=2,
                seed=3,
                params=params,
                alignment=case.get("alignment", ""),
            ),
            timeout=30,
        )
    started = responses[0].started
    assert started.params.variant == case["variant"] and started.alignment == alignment
    assert started.params.noise_samples == case.get("noise_samples", 1)
    offline = score_episode(
        MockVideoScorer(), frames, PROMPT, 4, 2, seed=3, alignment=alignment, **reward
    )
    steps = [k for r in responses for k in r.steps]
    rewards = [x for r in responses for x in r.rewards]
    assert steps == list(range(len(frames) - (alignment == "reset")))
    np.testing.assert_allclose(rewards, offline.rewards, atol=1e-6, rtol=0)
    np.testing.assert_allclose(clip.rewards, offline.rewards, atol=1e-6, rtol=0)
    paper = score_episode(MockVideoScorer(), frames, PROMPT, 4, 2, seed=3, alignment=alignment)
    assert not np.allclose(offline.rewards, paper.rewards)  # the parameters changed something


def test_contrastive_windows_on_the_tiny_video_model_follow_the_math(video_scorer):
    """The tiny AnimateDiff model scores a contrastive window with its negative branch, batched
    with a paper window, each as alone; a negative equal to the prompt gives zero reward."""
    frames = episode(8)
    latents = video_scorer.encode([EncodeJob(frames, latent_seeds(2, 0, 8))])[0]
    contrastive = WindowJob(
        latents[0:4], PROMPT, 1, variant="contrastive", negative_prompt="a dog", noise_samples=2
    )
    paper = WindowJob(latents[2:6], PROMPT, 2)
    together = video_scorer.score([contrastive, paper])
    for job, terms in zip([contrastive, paper], together, strict=True):
        alone = video_scorer.score([job])[0]
        np.testing.assert_allclose(terms.reward, alone.reward, atol=1e-5, rtol=0)
    c = together[0]
    assert c.rec_negative is not None and c.reward.shape == (4,)
    expect = np.sign(200.0 * (c.rec - c.rec_negative)) * np.log1p(
        np.abs(200.0 * (c.rec - c.rec_negative))
    )
    np.testing.assert_allclose(c.reward, expect, rtol=1e-4, atol=1e-5)
    same = WindowJob(latents[0:4], PROMPT, 1, variant="contrastive", negative_prompt=PROMPT)
    np.testing.assert_allclose(video_scorer.score([same])[0].reward, 0.0, atol=1e-6)
