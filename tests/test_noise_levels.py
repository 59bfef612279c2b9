"""The noise level t: one per episode (the authors' draw) or one per frame (the frame's seed).

A request's `timestep_seeds` fix the frames' noise levels: frames that share one share t, while
each frame's source noise still comes from its own seed. The actor sends one per episode by
default (`ActorConfig.noise_level`).
"""

from __future__ import annotations

import base64

import grpc
import numpy as np
import pytest
import torch

from tadpole.client import RewardClient, build_request
from tadpole.server.scorer import ScoreJob, draw_batch_noise, draw_timesteps

PROMPT = "a person standing"
LATENT = (4, 8, 8)


def job(frames, seeds, timestep_seeds=None, **kw) -> ScoreJob:
    ts = None if timestep_seeds is None else np.asarray(timestep_seeds, np.uint64)
    return ScoreJob(frames, PROMPT, np.asarray(seeds, np.uint64), timestep_seeds=ts, **kw)


def test_a_timestep_seed_sets_t_and_leaves_the_source_noise_alone(frames) -> None:
    seeds = [11, 12, 13, 14]
    plain = draw_batch_noise([job(frames[:4], seeds)], LATENT, vae_sample=True)
    fixed = draw_batch_noise([job(frames[:4], seeds, [7, 7, 8, 8])], LATENT, vae_sample=True)
    torch.testing.assert_close(fixed[1], plain[1], rtol=0, atol=0)  # eps: per frame, unchanged
    assert fixed[2] is not None and plain[2] is not None
    torch.testing.assert_close(fixed[2], plain[2], rtol=0, atol=0)  # VAE noise too
    t7, t8 = int(draw_timesteps(7, (400, 500), 1)[0]), int(draw_timesteps(8, (400, 500), 1)[0])
    assert fixed[0].tolist() == [t7, t7, t8, t8]
    assert len(set(plain[0].tolist())) > 1  # per-frame draws differ (seeds 11..14)
    # K draws per frame: K levels from the timestep seed, draw k the same whatever K is.
    k3 = draw_batch_noise(
        [job(frames[:2], [1, 2], [7, 7], noise_samples=3)], LATENT, vae_sample=False
    )
    assert k3[0].tolist() == draw_timesteps(7, (400, 500), 3).tolist() * 2
    assert k3[0][0] == t7
    with pytest.raises(ValueError, match="3 timestep seeds for 4 seeds"):
        job(frames[:4], seeds, [1, 2, 3])


def test_batch_invariance_holds_with_one_t_per_episode(tiny_scorer, frames) -> None:
    """Frames of two episodes in one request score as each frame does alone."""
    seeds = np.arange(200, 208)
    episode_t = [5, 5, 5, 5, 9, 9, 9, 9]
    batched = tiny_scorer.score([job(frames, seeds, episode_t)])[0]
    assert len(set(batched.timesteps[:4].tolist())) == 1
    assert len(set(batched.timesteps[4:].tolist())) == 1
    for i in range(len(frames)):
        single = tiny_scorer.score([job(frames[i : i + 1], seeds[i : i + 1], episode_t[i : i + 1])])
        np.testing.assert_allclose(single[0].reward, batched.reward[i : i + 1], atol=1e-5, rtol=0)
        assert single[0].timesteps[0] == batched.timesteps[i]
    per_frame = tiny_scorer.score([job(frames, seeds)])[0]
    assert not np.allclose(per_frame.reward, batched.reward)  # t differs, so the rewards do


def test_the_server_scores_an_episode_at_one_t_and_a_retry_is_identical(serve, frames) -> None:
    server = serve(scorer="mock")
    episodes = 12
    batch = np.concatenate([frames[:4]] * 3)  # (12, H, W, 3): 3 episodes of 4 frames
    seeds = np.arange(1000, 1012)
    ts: list[list[int]] = []
    with RewardClient(f"127.0.0.1:{server.port}") as client:
        for e in range(episodes // 3):
            timestep_seeds = np.repeat(np.arange(3) + 10 * e, 4)  # one per episode
            first = client.score(batch, PROMPT, seeds + 100 * e, timestep_seeds=timestep_seeds)
            retry = client.score(batch, PROMPT, seeds + 100 * e, timestep_seeds=timestep_seeds)
            np.testing.assert_array_equal(retry.rewards, first.rewards)
            np.testing.assert_array_equal(retry.timesteps, first.timesteps)
            for steps in first.timesteps.reshape(3, 4):
                assert len(set(steps.tolist())) == 1  # every frame of an episode: one t
                assert 400 <= steps[0] < 500
                ts.append(steps.tolist())
        assert len({t[0] for t in ts}) > 1  # a new t for each episode
        per_frame = client.score(batch, PROMPT, seeds)
        assert len(set(per_frame.timesteps.tolist())) > 4  # the per-frame draw stays
        fixed = client.score(
            batch[:2], PROMPT, [1, 2], noise_range=(450, 451), timestep_seeds=[3, 4]
        )
        assert fixed.timesteps.tolist() == [450, 450]  # drawn within the request's range
        with pytest.raises(ValueError, match="2 timestep seeds for 3 frames"):
            client.score(batch[:3], PROMPT, [1, 2, 3], timestep_seeds=[5, 6])
        request = build_request(batch[:3], PROMPT, [1, 2, 3], None, None, None, 0)
        request.timestep_seeds[:] = [5, 6]
        with pytest.raises(grpc.RpcError) as err:
            client.stub.Score(request, timeout=10)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "2 timestep_seeds for 3 frames" in err.value.details()


def test_http_takes_timestep_seeds_as_grpc_does(serve, frames) -> None:
    import httpx

    from tadpole.server.http import HttpServer, create_app

    server = serve(scorer="mock")
    http = HttpServer(create_app(lambda: server.core), "127.0.0.1", 0)
    port = http.start()
    try:
        with RewardClient(f"127.0.0.1:{server.port}") as client:
            expected = client.score(frames[:4], PROMPT, [1, 2, 3, 4], timestep_seeds=[9, 9, 8, 8])
        body = {
            "prompt": PROMPT,
            "frames": base64.b64encode(frames[:4].tobytes()).decode(),
            "shape": list(frames[:4].shape),
            "seeds": [1, 2, 3, 4],
            "timestep_seeds": [9, 9, 8, 8],
        }
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as web:
            got = web.post("/v1/score", json=body)
            bad = web.post("/v1/score", json={**body, "timestep_seeds": [9]})
    finally:
        http.stop()
    assert got.status_code == 200
    assert got.json()["timesteps"] == expected.timesteps.tolist()
    np.testing.assert_allclose(got.json()["rewards"], expected.rewards, rtol=0, atol=0)
    assert bad.status_code == 422 and "1 timestep_seeds for 4 frames" in bad.text


# --- the actor ------------------------------------------------------------------------------


class _Unavailable(grpc.RpcError):
    """A transient reward-server failure (the mock stands in for a server restart)."""

    def code(self) -> grpc.StatusCode:
        return grpc.StatusCode.UNAVAILABLE

    def details(self) -> str:
        return "the reward server is restarting"


class _Recorder:
    """`InProcessScorer(MockScorer())` that records every call; it can fail some calls once."""

    def __init__(self, fail_calls: frozenset[int] = frozenset()) -> None:
        from tadpole.common.scoring import InProcessScorer
        from tadpole.server.mock import MockScorer

        self.inner = InProcessScorer(MockScorer())
        self.calls: list[tuple[list[int], dict, np.ndarray, np.ndarray]] = []
        self.fail_calls, self.attempts = fail_calls, 0

    def score(self, frames, prompt, seeds=None, **options):
        self.attempts += 1
        if self.attempts in self.fail_calls:
            raise _Unavailable()
        result = self.inner.score(frames, prompt, seeds, **options)
        self.calls.append((list(seeds), options, result.timesteps, result.rewards))
        return result


def _run_actor(tmp_path, scorer: _Recorder, **overrides) -> list:
    from tadpole.actor import process
    from tadpole.actor.config import ActorConfig

    out = tmp_path / f"episodes-{len(list(tmp_path.iterdir()))}.msgpack"
    settings = dict(
        env="cartpole-swingup",
        learner="none",
        output=str(out),
        num_envs=2,
        seed=3,
        render_size=32,
        render_quality="fast",
        max_steps=6,
        episodes=4,
        eval_dir="",
        backoff_initial_s=0.01,
        backoff_max_s=0.02,
    )
    cfg = ActorConfig(**{**settings, **overrides})
    assert process.Actor(cfg, scorer=scorer).run() == 0
    return list(process.read_episodes(out))


def test_the_actor_scores_each_episode_at_one_t_and_per_frame_as_an_option(tmp_path) -> None:
    from tadpole.common.seeds import timestep_seed

    scorer = _Recorder()
    episodes = _run_actor(tmp_path, scorer)
    t_of: dict[int, set[int]] = {}
    for _, options, timesteps, _ in scorer.calls:
        assert options["noise_range"] == (400, 500)  # the task's range
        for ts_seed, t in zip(options["timestep_seeds"], timesteps.tolist(), strict=True):
            t_of.setdefault(ts_seed, set()).add(t)
    assert set(t_of) == {timestep_seed(3, "actor-0", e) for e in range(4)}  # one per episode
    assert all(len(ts) == 1 for ts in t_of.values())  # every frame of an episode: one t
    assert len({next(iter(ts)) for ts in t_of.values()}) > 1  # episodes differ

    per_frame = _Recorder()
    _run_actor(tmp_path, per_frame, noise_level="frame")
    assert all("timestep_seeds" not in options for _, options, _, _ in per_frame.calls)
    env0_first_episode = [timesteps[0] for _, _, timesteps, _ in per_frame.calls[:6]]
    assert len(set(env0_first_episode)) > 1  # t drawn per frame

    fixed = _Recorder()
    _run_actor(tmp_path, fixed, noise_range=(450, 451), episodes=2)
    assert {t for _, _, timesteps, _ in fixed.calls for t in timesteps.tolist()} == {450}
    assert len(episodes) == 4


def test_a_retried_step_gets_identical_rewards_with_one_t_per_episode(tmp_path) -> None:
    calm = _run_actor(tmp_path, _Recorder())
    flaky = _Recorder(fail_calls=frozenset({2, 5, 6, 11}))  # some steps fail, then succeed
    retried = _run_actor(tmp_path, flaky)
    assert flaky.attempts == len(flaky.calls) + 4
    assert [e.episode for e in retried] == [e.episode for e in calm]
    for a, b in zip(calm, retried, strict=True):
        np.testing.assert_array_equal(a.text_reward, b.text_reward)
        np.testing.assert_array_equal(a.action, b.action)


# --- video: one t per episode for every window (the authors'), per window as the option ------


class _VideoRecorder:
    """A MockVideoScorer that records the noise level of every window it scores."""

    def __init__(self) -> None:
        from tadpole.server.video import MockVideoScorer

        self.inner = MockVideoScorer()
        self.window_t: list[int] = []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def score(self, jobs):
        terms = self.inner.score(jobs)
        for j, t in zip(jobs, terms, strict=True):
            self.window_t += t.timesteps.reshape(j.windows, j.window)[:, 0].tolist()
        return terms


@pytest.mark.parametrize("path", ["stream", "clip"])
def test_every_window_of_a_video_episode_shares_one_t_and_episodes_differ(path) -> None:
    """Streamed (VideoSession) and offline (ScoreClip) over real gRPC: by default each
    episode's windows all have one t, the session's; the next episode draws another; and
    noise_level="window" draws t per window."""
    from concurrent import futures

    from tadpole.common.seeds import session_timestep_seed, video_seed
    from tadpole.common.serve_config import ServeConfig
    from tadpole.server.video_core import VideoCore
    from tadpole.server.video_service import add_video_service
    from tadpole.video_client import VideoSession, score_clip

    recorder = _VideoRecorder()
    core = VideoCore(recorder, ServeConfig(max_delay_ms=1.0))  # type: ignore[arg-type]
    server = grpc.server(futures.ThreadPoolExecutor(8))
    add_video_service(server, lambda: core)
    address = f"127.0.0.1:{server.add_insecure_port('127.0.0.1:0')}"
    server.start()
    frames = np.random.default_rng(1).integers(0, 256, (12, 32, 32, 3), dtype=np.uint8)

    def windows_t(seed: int, **options) -> list[int]:
        recorder.window_t = []
        if path == "clip":
            score_clip(address, frames, PROMPT, 4, 2, seed=seed, **options)
        else:
            with VideoSession(address, PROMPT, 4, 2, seed=seed, **options) as session:
                for frame in frames:
                    session.send(frame)
                session.end()
        return list(recorder.window_t)

    try:
        per_episode = [windows_t(video_seed(3, "actor-0", e)) for e in range(4)]
        for e, ts in enumerate(per_episode):
            assert len(ts) == 5  # windows ending at frames 4, 6, 8, 10 and 12
            expected = int(draw_timesteps(session_timestep_seed(video_seed(3, "actor-0", e)),
                                          (500, 600), 1)[0])  # fmt: skip
            assert set(ts) == {expected}  # one t, the session's
        assert len({ts[0] for ts in per_episode}) > 1  # the next episode gets another
        explicit = windows_t(video_seed(3, "actor-0", 0), noise_level="episode")
        assert explicit == per_episode[0]
        per_window = windows_t(video_seed(3, "actor-0", 0), noise_level="window")
        assert len(set(per_window)) > 1  # the option: t per window
        with pytest.raises(grpc.RpcError, match="noise_level must be one of episode, window"):
            windows_t(1, noise_level="frame")
    finally:
        server.stop(0).wait()
        core.close_all()


def test_seeds_are_derived_in_one_module_only() -> None:
    """Actors, gym wrappers and video sessions derive seeds through tadpole.common.seeds; no
    second hash of seeds (SeedSequence, blake2b) is left beside it."""
    from pathlib import Path

    import tadpole
    from tadpole.common import seeds

    root = Path(tadpole.__file__).parent
    others = [
        str(p.relative_to(root))
        for p in root.rglob("*.py")
        if p.name != "seeds.py" and ("SeedSequence" in p.read_text() or "blake2b" in p.read_text())
    ]
    assert others == []
    tags = {
        seeds.frame_seed(1, "a", 2, 3),
        seeds.timestep_seed(1, "a", 2),
        seeds.video_seed(1, "a", 2),
        seeds.reset_seed(1, "a", 2),
        seeds.env_seed(1, "a", 2),
        seeds.latent_seed(1, 2),
        seeds.window_seed(1, 2),
        seeds.session_timestep_seed(1),
    }
    assert len(tags) == 8 and all(0 <= s < 2**63 for s in tags)  # kinds never collide


def test_the_video_actor_sends_one_t_per_episode_and_per_window_with_noise_level_frame(
    serve, tmp_path
) -> None:
    """A `--video` actor over real gRPC: by default its episodes' rewards are ScoreClip's with
    one t per episode; `--noise-level frame` gives ScoreClip's with t per window."""
    from tadpole.actor.envs import make_env
    from tadpole.common.seeds import video_seed
    from tadpole.video_client import score_clip

    server = serve(scorer="mock", video_scorer="mock")
    address = f"127.0.0.1:{server.port}"
    for level, session_level, other in (("episode", "episode", "window"),
                                        ("frame", "window", "episode")):  # fmt: skip
        video = dict(video=True, video_window=4, video_stride=2, num_envs=1, episodes=2)
        episodes = _run_actor(tmp_path, None, reward_server=address, noise_level=level, **video)
        assert len(episodes) == 2
        for ep in episodes:
            env = make_env("cartpole-swingup", seed=0, render_size=32, render_quality="fast")
            try:
                env.reset(seed=ep.seed)
                frames = [env.render()]
                for action in ep.action:
                    env.step(action)
                    frames.append(env.render())
            finally:
                env.close()
            seed = video_seed(3, "actor-0", ep.episode)

            def clip(noise_level: str, ep=ep, frames=frames, seed=seed) -> np.ndarray:
                return np.asarray(score_clip(address, np.stack(frames), ep.prompt, 4, 2,
                                             seed=seed, alignment="reset",
                                             noise_level=noise_level).rewards)  # fmt: skip

            np.testing.assert_allclose(ep.text_reward, clip(session_level), rtol=1e-6)
            assert not np.allclose(ep.text_reward, clip(other), rtol=1e-6)
