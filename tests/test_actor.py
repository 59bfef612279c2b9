"""The actor on real MuJoCo and real gRPC: an in-process mock reward server and a fake learner,
both on loopback ports, restarted under it; a real `python -m tadpole.actor.process` for
SIGTERM. Every episode must arrive exactly once with the reward server's rewards."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent import futures
from dataclasses import replace
from pathlib import Path

import grpc
import numpy as np
import pytest

from tadpole.actor import rendering
from tadpole.config import parse

rendering.ensure_gl_backend()  # before anything imports mujoco

from tadpole.actor import process  # noqa: E402
from tadpole.actor.config import ActorConfig  # noqa: E402
from tadpole.actor.envs import make_env  # noqa: E402
from tadpole.common import seeds  # noqa: E402
from tadpole.common.episodes import Episode, EpisodeError, decode_episode  # noqa: E402
from tadpole.protos import learner_pb2, learner_pb2_grpc  # noqa: E402
from tadpole.server.mock import MockScorer  # noqa: E402
from tadpole.server.scorer import ScoreJob  # noqa: E402

TASK = "cartpole-swingup"
STEPS = 6  # agent steps per test episode


class FakeLearner(learner_pb2_grpc.LearnerServiceServicer):
    """A fake for the learner: a real gRPC LearnerService on a loopback port that answers
    uniform random actions (random=True), stores decoded episodes in memory keyed by
    (actor_id, episode) and drops duplicates. Tests can make it refuse episodes, lose acks
    (store, then fail the call), ask for one evaluation, and restart it on the same port; the
    store outlives restarts, as a learner's disk would."""

    def __init__(self, obs_dim: int, action_dim: int, task: str = TASK) -> None:
        self.obs_dim, self.action_dim, self.task = obs_dim, action_dim, task
        self.episodes: dict[tuple[str, int], Episode] = {}
        self.stores = 0  # episodes stored (a duplicate is never stored)
        self.duplicates = 0
        self.acts: list[learner_pb2.ActRequest] = []
        self.refuse_episodes = False  # PutEpisode fails with UNAVAILABLE before storing
        self.lose_acks = 0  # this many stored episodes get UNAVAILABLE instead of their ack
        self.request_eval = False  # the next new episode's ack asks for an evaluation
        self.port = 0
        self._lock = threading.Lock()
        self._rng = np.random.default_rng(0)
        self._server: grpc.Server | None = None

    def start(self) -> int:
        """Listens on `port` (0 the first time: a free one; then the same one again)."""
        server = grpc.server(futures.ThreadPoolExecutor(8), options=[("grpc.so_reuseport", 0)])
        learner_pb2_grpc.add_LearnerServiceServicer_to_server(self, server)
        port = server.add_insecure_port(f"127.0.0.1:{self.port}")
        assert port, f"could not listen on {self.port}"
        server.start()
        self._server, self.port = server, port
        return port

    def stop(self) -> None:
        """Stops at once, cancelling calls in flight (a crash, for the actor)."""
        if self._server is not None:
            self._server.stop(0).wait()
            self._server = None

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def GetInfo(self, request, context):
        return learner_pb2.LearnerInfo(
            version="fake",
            task=self.task,
            obs_dim=self.obs_dim,
            action_dim=self.action_dim,
            max_act_batch=16,
        )

    def Act(self, request, context):
        n = len(request.env_ids)
        if list(request.shape) != [n, self.obs_dim] or len(request.states) != n * self.obs_dim * 4:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"bad states {list(request.shape)}")
        with self._lock:
            self.acts.append(request)
            actions = self._rng.uniform(-1, 1, (n, self.action_dim)).astype("<f4")
        return learner_pb2.ActResponse(
            actions=actions.tobytes(), shape=[n, self.action_dim], random=True
        )

    def PutEpisode(self, request, context):
        if self.refuse_episodes:
            context.abort(grpc.StatusCode.UNAVAILABLE, "fake learner: not taking episodes")
        try:
            episode = decode_episode(request.payload)
        except EpisodeError as e:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(e))
        key = (request.actor_id, request.episode)
        assert key == (episode.actor_id, episode.episode)
        with self._lock:
            duplicate = key in self.episodes
            ask = False
            if duplicate:
                self.duplicates += 1
            else:
                self.episodes[key] = episode
                self.stores += 1
                ask, self.request_eval = self.request_eval, False
            if self.lose_acks and not duplicate:
                self.lose_acks -= 1
                context.abort(grpc.StatusCode.UNAVAILABLE, "fake learner: ack lost")
        return learner_pb2.EpisodeAck(
            actor_id=key[0],
            episode=key[1],
            duplicate=duplicate,
            env_steps=sum(e.steps for e in self.episodes.values()),
            request_eval=ask,
        )


def wait_for(condition: Callable[[], object], what: str, timeout: float = 60.0) -> None:
    until = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < until, f"timed out waiting for {what}"
        time.sleep(0.02)


class Running:
    """An Actor running in a thread, with its stop flag and exit status."""

    def __init__(self, config: ActorConfig) -> None:
        self.actor = process.Actor(config)
        self.stop = threading.Event()
        self.status: int | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        self.status = self.actor.run(self.stop)

    def finish(self, timeout: float = 60.0) -> int:
        self.stop.set()
        return self.join(timeout)

    def join(self, timeout: float = 60.0) -> int:
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "the actor did not finish"
        assert self.status is not None
        return self.status


@pytest.fixture(scope="module")
def dims() -> tuple[int, int]:
    env = make_env(TASK, render_size=16, render_quality="fast")
    try:
        return int(env.observation_space.shape[0]), int(env.action_space.shape[0])
    finally:
        env.close()


@pytest.fixture
def learner(dims):
    fake = FakeLearner(*dims)
    fake.start()
    yield fake
    fake.stop()


@pytest.fixture
def reward(serve):
    return serve(scorer="mock")


def actor_config(reward, learner, tmp_path: Path, **overrides) -> ActorConfig:
    fields = dict(
        env=TASK,
        reward_server=f"127.0.0.1:{reward.port}" if reward is not None else "127.0.0.1:1",
        learner=learner if isinstance(learner, str) else learner.address,
        num_envs=2,
        seed=3,
        render_size=64,
        render_quality="fast",
        max_steps=STEPS,
        episodes=6,
        eval_dir=str(tmp_path / "eval"),
        reward_timeout_s=1.0,
        learner_timeout_s=1.0,
        backoff_initial_s=0.02,
        backoff_max_s=0.3,
        flush_timeout_s=10.0,
        log_every_s=0.0,
    )
    fields.update(overrides)
    return ActorConfig(**fields)


def assert_exactly_once(episodes: dict[tuple[str, int], Episode], count: int, cfg: ActorConfig):
    """Episodes 0..count-1 of this actor, each once, each complete."""
    assert sorted(episodes) == [(cfg.actor_id, e) for e in range(count)]
    for (_, number), ep in episodes.items():
        assert ep.episode == number and ep.steps == STEPS and ep.task == TASK
        assert ep.env_index == number % cfg.num_envs  # rounds: env i runs episodes i, i+K, ...
        assert np.isfinite(ep.obs).all() and np.isfinite(ep.text_reward).all()


def replay(episodes: list[Episode], cfg: ActorConfig) -> None:
    """Re-runs each env's episodes on a fresh env with the same seed and actions: the states
    and gt rewards must match, and the rewards must be the mock scorer's for the re-rendered
    frames with the actor's per-frame seeds (what the reward server returns for them)."""
    scorer = MockScorer()
    assert len({ep.seed for ep in episodes}) == len(episodes)  # each episode its own reset seed
    for index in range(cfg.num_envs):
        # newest first, on an env built with another seed: Episode.seed alone reproduces each
        mine = sorted((e for e in episodes if e.env_index == index), key=lambda e: -e.episode)
        env = make_env(TASK, seed=12345, render_size=64, render_quality="fast")
        try:
            for ep in mine:
                assert ep.seed == seeds.reset_seed(cfg.seed, cfg.actor_id, ep.episode)
                obs, _ = env.reset(seed=ep.seed)
                np.testing.assert_array_equal(obs, ep.obs[0])
                frames, gt = [], []
                for t, action in enumerate(ep.action):
                    obs, _, _, _, info = env.step(action)
                    np.testing.assert_array_equal(obs, ep.obs[t + 1])
                    frames.append(env.render())
                    gt.append(info["gt_reward"])
                frame_seeds = [
                    seeds.frame_seed(cfg.seed, cfg.actor_id, ep.episode, t, 0)
                    for t in range(ep.steps)
                ]
                episode_t = seeds.timestep_seed(cfg.seed, cfg.actor_id, ep.episode)
                job = ScoreJob(
                    np.stack(frames),
                    ep.prompt,
                    np.array(frame_seeds, np.uint64),
                    timestep_seeds=(  # the actor's default: one noise level t per episode
                        np.full(ep.steps, episode_t, np.uint64)
                        if cfg.noise_level == "episode"
                        else None
                    ),
                )
                expected = scorer.score([job])[0].reward
                np.testing.assert_allclose(ep.text_reward, expected, rtol=1e-5, atol=1e-6)
                np.testing.assert_allclose(ep.view_rewards[:, 0], ep.text_reward)
                np.testing.assert_allclose(ep.reward, ep.text_reward)  # no success bonus here
                np.testing.assert_allclose(ep.gt_reward, gt, rtol=1e-6)
        finally:
            env.close()


# --- pure parts ---------------------------------------------------------------------------------


def test_seeds_are_stable_distinct_and_in_range():
    a = seeds.frame_seed(1, "actor-0", 5, 7, 0)
    assert a == seeds.frame_seed(1, "actor-0", 5, 7, 0)
    others = {
        seeds.frame_seed(*args)
        for args in [
            (2, "actor-0", 5, 7, 0),
            (1, "actor-1", 5, 7, 0),
            (1, "actor-0", 6, 7, 0),
            (1, "actor-0", 5, 8, 0),
            (1, "actor-0", 5, 7, 1),
        ]
    }
    assert a not in others and len(others) == 5
    assert all(0 <= s < 2**63 for s in others | {a})
    assert 0 <= seeds.env_seed(0, "actor-0", 3) < 2**31


def test_config_refuses_bad_settings_and_builds_from_flags():
    with pytest.raises(ValueError, match="max_backlog .2. must hold one round"):
        ActorConfig(num_envs=4, max_backlog=2)
    with pytest.raises(ValueError, match="num_envs must be at least 1"):
        ActorConfig(num_envs=0)
    with pytest.raises(ValueError, match="--output is for --learner none"):
        ActorConfig(output="x.msgpack")
    with pytest.raises(ValueError, match="cameras must name"):
        ActorConfig(cameras=" , ")
    cfg = parse(
        ActorConfig,
        [
            "--env",
            TASK,
            "--num-envs",
            "3",
            "--cameras",
            "0,cam1",
            "--eval-only",
            "--learner",
            "none",
            "--max-steps",
            "9",
        ],
        prog="tadpole actor",
    )
    assert (cfg.env, cfg.num_envs, cfg.eval_only, cfg.local, cfg.max_steps) == (
        TASK,
        3,
        True,
        True,
        9,
    )
    assert cfg.camera_list == (0, "cam1")


def test_backoff_grows_with_jitter_and_is_capped():
    import random

    backoff = process.Backoff(0.01, 0.04, random.Random(0))
    stop = threading.Event()
    waits = []
    for _ in range(5):
        started = time.monotonic()
        backoff.wait(stop)
        waits.append(time.monotonic() - started)
    assert waits[0] >= 0.005 and all(0.02 - 0.002 <= w for w in waits[2:])
    assert max(waits) < 0.04 + 0.05
    stop.set()
    with pytest.raises(process.Stopped):
        backoff.wait(stop)


# --- against the fake learner and the mock reward server ---------------------------------------


def test_every_episode_arrives_once_with_the_reward_servers_rewards(reward, learner, tmp_path):
    cfg = actor_config(reward, learner, tmp_path)
    assert Running(cfg).join() == 0
    assert_exactly_once(learner.episodes, 6, cfg)
    assert learner.duplicates == 0 and learner.stores == 6
    replay(list(learner.episodes.values()), cfg)
    # one Act per lockstep step for both envs; `first` only on each episode's first step
    assert len(learner.acts) == 3 * STEPS
    assert all(list(a.env_ids) == [0, 1] and a.actor_id == cfg.actor_id for a in learner.acts)
    assert [a.first[0] for a in learner.acts[: STEPS + 1]] == [True] + [False] * (STEPS - 1) + [
        True
    ]
    assert all(a.explore and not a.eval for a in learner.acts)
    ep = learner.episodes[(cfg.actor_id, 0)]
    assert ep.extra["random_steps"] == STEPS and not ep.eval
    assert ep.prompt == make_env(TASK, render_size=16).default_prompt


def test_learner_restart_and_lost_acks_lose_and_duplicate_nothing(reward, learner, tmp_path):
    learner.lose_acks = 1  # the first episode is stored but its ack never arrives: a resend
    run = Running(actor_config(reward, learner, tmp_path, episodes=None))
    wait_for(lambda: learner.stores >= 2, "two episodes")
    learner.stop()  # a crash: calls in flight are cut off
    time.sleep(0.5)
    assert run.actor.link is not None
    failures = run.actor.link.act_retries.failures + run.actor.link.put_retries.failures
    learner.start()  # the same port again
    stored_at_restart = learner.stores
    wait_for(lambda: learner.stores >= stored_at_restart + 4, "episodes after the restart")
    assert run.finish() == 0
    stats = run.actor.stats
    assert stats.delivered == stats.episodes >= 6
    assert_exactly_once(learner.episodes, stats.episodes, run.actor.config)
    assert learner.duplicates >= 1 and stats.duplicates == learner.duplicates
    assert failures > 0  # it saw the learner go away, and rode it out
    replay(list(learner.episodes.values()), run.actor.config)


def test_reward_server_restart_retries_the_step_with_the_same_seeds(
    serve, reward, learner, tmp_path
):
    run = Running(actor_config(reward, learner, tmp_path, episodes=None))
    wait_for(lambda: learner.stores >= 2, "two episodes")
    port = reward.port
    reward.stop(0)
    time.sleep(0.5)
    steps_while_down = run.actor.stats.env_steps
    time.sleep(0.5)
    assert run.actor.stats.env_steps == steps_while_down  # a step without rewards never ends
    serve(scorer="mock", port=port)
    stored_at_restart = learner.stores
    wait_for(lambda: learner.stores >= stored_at_restart + 4, "episodes after the restart")
    assert run.finish() == 0
    assert run.actor.scorer is not None and run.actor.scorer.failures > 0
    stats = run.actor.stats
    assert_exactly_once(learner.episodes, stats.episodes, run.actor.config)
    replay(list(learner.episodes.values()), run.actor.config)  # rewards as if never down


def test_full_backlog_pauses_stepping_until_acks_arrive(reward, learner, tmp_path, capsys):
    learner.refuse_episodes = True
    cfg = actor_config(reward, learner, tmp_path, episodes=None, num_envs=1, max_backlog=2)
    run = Running(cfg)
    wait_for(lambda: run.actor.stats.paused, "the actor to pause")
    steps = run.actor.stats.env_steps
    time.sleep(0.5)
    assert run.actor.stats.env_steps == steps == 2 * STEPS  # two episodes, then nothing
    assert run.actor.stats.episodes == 2 and not learner.episodes
    learner.refuse_episodes = False
    wait_for(lambda: learner.stores >= 4, "episodes after the pause")
    assert run.finish() == 0
    assert_exactly_once(learner.episodes, run.actor.stats.episodes, cfg)
    err = capsys.readouterr().err
    assert "paused: 2 episodes await the learner's acknowledgement (max_backlog 2)" in err
    assert "not taking episodes" in err and "resumed after" in err


def test_eval_request_runs_a_deterministic_round_and_writes_a_readable_video(
    reward, learner, tmp_path, capsys, monkeypatch
):
    import imageio.v3 as iio

    learner.request_eval = True
    cfg = actor_config(reward, learner, tmp_path, episodes=None)
    run = Running(cfg)
    wait_for(lambda: run.actor.stats.eval_episodes >= 2, "an eval round")
    assert run.finish() == 0
    evals = sorted((e for e in learner.episodes.values() if e.eval), key=lambda e: e.episode)
    assert len(evals) == 2 and evals[1].episode == evals[0].episode + 1
    eval_acts = [a for a in learner.acts if a.eval]
    assert len(eval_acts) == STEPS and not any(a.explore for a in eval_acts)
    video = Path(cfg.eval_dir) / f"{cfg.actor_id}-episode{evals[0].episode:06d}.mp4"
    assert run.actor.stats.last_eval_video == str(video)
    # imageio's ffmpeg reader forks with a preexec_fn unless told not to (see actor/video.py)
    monkeypatch.setenv("IMAGEIO_FFMPEG_NO_PREVENT_SIGINT", "1")
    frames = iio.imread(video)
    assert frames.shape == (STEPS + 1, 64, 64, 3) and frames.dtype == np.uint8
    # the video shows env 0's episode: compare with a replay's frames (H.264 is lossy)
    env = make_env(TASK, seed=evals[0].seed, render_size=64, render_quality="fast")
    try:
        obs, _ = env.reset(seed=evals[0].seed)  # the episode's own reset seed
        np.testing.assert_array_equal(obs, evals[0].obs[0])
        expected = [env.render()]
        for action in evals[0].action:
            env.step(action)
            expected.append(env.render())
    finally:
        env.close()
    error = np.abs(frames.astype(float) - np.stack(expected).astype(float)).mean()
    assert error < 6.0, error
    out = capsys.readouterr().out
    assert f"eval episodes {evals[0].episode}-{evals[1].episode}: gt return" in out
    assert "success 0/2" in out and str(video) in out


def test_a_learner_for_another_task_is_a_one_line_error(reward, dims, tmp_path, capsys):
    wrong = FakeLearner(dims[0] + 1, dims[1], task=TASK)
    wrong.start()
    try:
        status = Running(actor_config(reward, wrong, tmp_path)).join()
    finally:
        wrong.stop()
    assert status == 1
    err = capsys.readouterr().err
    assert f"error: the learner at {wrong.address} expects obs_dim {dims[0] + 1}" in err


def test_a_restarted_actor_reusing_episode_numbers_is_stopped(reward, learner, tmp_path, capsys):
    cfg = actor_config(reward, learner, tmp_path, episodes=2)
    assert Running(cfg).join() == 0
    assert Running(cfg).join() == 1  # same id, numbering from 0 again: the learner drops them
    assert "the learner already has episode 0 of 'actor-0'" in capsys.readouterr().err
    assert Running(replace(cfg, first_episode=2)).join() == 0
    assert_exactly_once(learner.episodes, 4, cfg)


def test_local_mode_writes_episodes_to_a_msgpack_file(reward, tmp_path):
    out = tmp_path / "episodes.msgpack"
    cfg = actor_config(reward, "none", tmp_path, output=str(out), episodes=3, eval_every=2)
    assert Running(cfg).join() == 0
    episodes = list(process.read_episodes(out))
    assert [e.episode for e in episodes] == [0, 1, 2]
    assert [e.env_index for e in episodes] == [0, 1, 0]  # the last round has one env
    assert [e.eval for e in episodes] == [False, False, True]  # every 2nd round evaluates
    assert (Path(cfg.eval_dir or "") / "actor-0-episode000002.mp4").stat().st_size > 0
    replay(episodes, cfg)
    data = out.read_bytes()
    (tmp_path / "torn.msgpack").write_bytes(data[: len(data) - 10])
    with pytest.raises(EpisodeError):
        list(process.read_episodes(tmp_path / "torn.msgpack"))


# --- a real actor process -------------------------------------------------------------------------


def test_sigterm_stops_a_real_actor_process_cleanly(reward, learner, tmp_path):
    cfg = actor_config(reward, learner, tmp_path, episodes=None)
    flags = [
        "--env",
        TASK,
        "--reward-server",
        cfg.reward_server,
        "--learner",
        learner.address,
        "--num-envs",
        "2",
        "--render-size",
        "64",
        "--render-quality",
        "fast",
        "--max-steps",
        str(STEPS),
        "--log-every-s",
        "0.5",
        "--eval-dir",
        cfg.eval_dir or "",
        "--seed",
        "3",
    ]
    proc = subprocess.Popen(
        [sys.executable, "-m", "tadpole.actor.process", *flags],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "MUJOCO_GL": os.environ["MUJOCO_GL"]},
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout or []), daemon=True)
    reader.start()
    try:

        def progressed() -> bool:
            return proc.poll() is not None or (
                learner.stores >= 4 and any("env steps (" in line for line in lines)
            )

        wait_for(progressed, "episodes and a progress line", 120)
        assert proc.poll() is None, "".join(lines)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    reader.join(10)
    out = "".join(lines)
    assert proc.returncode == 0, out
    assert "SIGTERM: finishing" in out and "stopped:" in out
    count = learner.stores
    assert count % 2 == 0  # whole rounds only: the round in flight was dropped, not half-sent
    assert_exactly_once(learner.episodes, count, replace(cfg, episodes=count))


# --- Video-TADPoLe: one streaming session per env episode ---------------------------------------


def rerender(ep: Episode, cfg: ActorConfig) -> np.ndarray:
    """The (T, H, W, 3) frames an episode's actions render on a fresh env reset with its seed."""
    env = make_env(TASK, seed=ep.seed, render_size=64, render_quality="fast")
    try:
        obs, _ = env.reset(seed=ep.seed)  # each episode its own reset seed
        np.testing.assert_array_equal(obs, ep.obs[0])
        frames = [env.render()] if cfg.video_alignment == "reset" else []  # o_0
        for action in ep.action:
            env.step(action)
            frames.append(env.render())
        return np.stack(frames)
    finally:
        env.close()


def assert_video_rewards_are_offline_clips(episodes, cfg: ActorConfig, address: str) -> None:
    """Each episode's rewards equal ScoreClip of its re-rendered frames with its seed."""
    from tadpole.client import RewardClient
    from tadpole.protos import video_pb2

    n, stride = cfg.video_windowing()
    # Without an alignment field ScoreClip scores the same windows labelled "step" (o_0 has
    # its own reward): the reset alignment's rewards are those of frames 1..T.
    options = {}
    if "alignment" in video_pb2.ScoreClipRequest.DESCRIPTOR.fields_by_name:
        options["alignment"] = cfg.video_alignment
    with RewardClient(address) as client:
        for ep in episodes:
            frames = rerender(ep, cfg)
            seed = seeds.video_seed(cfg.seed, cfg.actor_id, ep.episode)
            clip = client.score_clip(frames, ep.prompt, n, stride, seed=seed, **options)
            offline = clip.rewards if options or cfg.video_alignment == "step" else clip.rewards[1:]
            np.testing.assert_allclose(ep.text_reward, offline, rtol=1e-6)
            np.testing.assert_allclose(ep.view_rewards[:, 0], ep.text_reward)
            np.testing.assert_allclose(ep.reward, ep.text_reward)


@pytest.fixture
def video_reward(serve):
    return serve(scorer="mock", video_scorer="mock")


def test_video_episodes_arrive_once_with_the_offline_clip_rewards(video_reward, learner, tmp_path):
    cfg = actor_config(
        video_reward, learner, tmp_path, episodes=4, video=True, video_window=4, video_stride=2
    )
    assert cfg.video_windowing() == (4, 2)
    run = Running(cfg)
    assert run.join() == 0
    assert_exactly_once(learner.episodes, 4, cfg)
    assert run.actor.stats.video_replays == 0
    ep = learner.episodes[(cfg.actor_id, 0)]
    assert {k: ep.extra[k] for k in ("video_window", "video_stride", "video_reset_frame")} == {
        "video_window": 4.0,
        "video_stride": 2.0,
        "video_reset_frame": 1.0,
    }
    assert_video_rewards_are_offline_clips(
        list(learner.episodes.values()), cfg, f"127.0.0.1:{video_reward.port}"
    )


def test_a_broken_video_stream_replays_the_episode_to_a_new_session(
    serve, video_reward, learner, tmp_path
):
    """The reward server restarts mid-episode: the broken streams are replayed frame by frame to
    new sessions with the same seeds; every episode still arrives once, rewards unchanged."""
    cfg = actor_config(video_reward, learner, tmp_path, episodes=None, video=True)
    run = Running(cfg)
    wait_for(lambda: learner.stores >= 2, "two episodes")
    port = video_reward.port
    video_reward.stop(0)
    wait_for(lambda: run.actor.scorer is not None and run.actor.scorer.failures > 0, "a failure")
    restarted = serve(scorer="mock", video_scorer="mock", port=port)
    stored_at_restart = learner.stores
    wait_for(lambda: learner.stores >= stored_at_restart + 4, "episodes after the restart")
    assert run.finish() == 0
    stats = run.actor.stats
    assert_exactly_once(learner.episodes, stats.episodes, run.actor.config)
    assert stats.video_replays > 0
    assert_video_rewards_are_offline_clips(
        list(learner.episodes.values()), run.actor.config, f"127.0.0.1:{restarted.port}"
    )


def test_video_settings_are_checked():
    with pytest.raises(ValueError, match="video_window is for --video"):
        ActorConfig(video_window=4)
    with pytest.raises(ValueError, match="video_stride .5. must be at most video_window .4."):
        ActorConfig(video=True, video_window=4, video_stride=5)
    assert ActorConfig(env="dog-walk", video=True).video_windowing() == (4, 1)


def test_an_in_process_scorer_stands_in_for_the_reward_server(tmp_path):
    """The same Actor with `InProcessScorer(MockScorer())` in place of the remote client (no
    reward server at all) gives the rewards the mock server gives."""
    from tadpole.common.scoring import InProcessScorer

    out = tmp_path / "episodes.msgpack"
    cfg = actor_config(None, "none", tmp_path, output=str(out), episodes=2)
    scorer = InProcessScorer(MockScorer())
    actor = process.Actor(cfg, scorer=scorer)
    assert actor.run() == 0
    assert scorer.calls == STEPS  # one request per lockstep step, both envs in it
    replay(list(process.read_episodes(out)), cfg)


class _Failing(MockScorer):
    """A mock that stands in for a scorer with a bug: every call raises."""

    def score(self, jobs):
        raise RuntimeError("a deterministic scorer bug")


def test_a_deterministic_server_failure_stops_the_actor_instead_of_looping(
    serve, learner, tmp_path, capsys
):
    server = serve(scorer_factory=_Failing)
    cfg = actor_config(server, learner, tmp_path, episodes=1)
    run = Running(cfg)
    assert run.join() == 1
    assert run.actor.scorer is not None and run.actor.scorer.failures == 0  # never retried
    assert "Score on reward server" in capsys.readouterr().err
