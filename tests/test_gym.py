"""The Gymnasium wrappers on real MuJoCo envs rendering rgb frames, scored by a real gRPC server.

Gymnasium's own InvertedPendulum-v5 (64x64 renders) and a TADPoLe env (`make_env`) are
stepped, rendered and scored through the mock scorer on port 0; every reward is checked
against the server's reward for the same frame and seed.
"""

from __future__ import annotations

import importlib.util
import threading

import numpy as np
import pytest

if importlib.util.find_spec("gymnasium") is None or importlib.util.find_spec("mujoco") is None:
    pytest.skip("needs gymnasium and mujoco (the sim extra)", allow_module_level=True)

from tadpole.actor import rendering  # noqa: E402

rendering.ensure_gl_backend()  # before gymnasium's MuJoCo envs import mujoco

import gymnasium as gym  # noqa: E402

from tadpole.client import RewardClient  # noqa: E402
from tadpole.common.scoring import InProcessScorer  # noqa: E402
from tadpole.common.seeds import frame_seed, timestep_seed, video_seed  # noqa: E402
from tadpole.gym import prepare_frame  # noqa: E402
from tadpole.protos import video_pb2  # noqa: E402
from tadpole.server.mock import MockScorer  # noqa: E402
from tadpole.server.scorer import ScoreJob  # noqa: E402

PROMPT = "a pole balanced upright"
SIDE = 64
RESET = (
    {"alignment": "reset"}
    if "alignment" in video_pb2.ScoreClipRequest.DESCRIPTOR.fields_by_name
    else {}
)
"""ScoreClip in the authors' alignment (o_0 first), as the video wrapper streams by default.
Without the field, ScoreClip labels the same windows "step" (o_0 has its own reward): the
wrapper's rewards are then those of frames 1..T."""


class RecordingScorer(MockScorer):
    """MockScorer (standing in for the model) that records each request's frame shape."""

    def __init__(self):
        super().__init__()
        self.shapes: list[tuple[int, ...]] = []
        self._lock = threading.Lock()

    def score(self, jobs):
        with self._lock:
            self.shapes.extend(j.frames.shape for j in jobs)
        return super().score(jobs)


@pytest.fixture(params=["server", "in-process"])
def scored(request, serve):
    """A mock scorer that records its requests, and a FrameScorer for it: a RewardClient of a
    server running it, or the same scorer in this process (`InProcessScorer`, no server)."""
    scorer = RecordingScorer()
    if request.param == "in-process":
        yield scorer, InProcessScorer(scorer)
        return
    server = serve(scorer_factory=lambda: scorer)
    with RewardClient(f"127.0.0.1:{server.port}") as client:
        yield scorer, client


def pendulum(**kw) -> gym.Env:
    return gym.make("InvertedPendulum-v5", render_mode="rgb_array", width=SIDE, height=SIDE, **kw)


def expected(frame: np.ndarray, seed: int, t_seed: int | None = None) -> tuple[float, float, float]:
    """The mock server's reward, align and rec for one frame, seed and timestep seed (None:
    t drawn from the frame's seed), computed in-process."""
    t_seeds = None if t_seed is None else np.array([t_seed], np.uint64)
    job = ScoreJob(frame[None], PROMPT, np.array([seed], np.uint64), timestep_seeds=t_seeds)
    terms = MockScorer().score([job])[0]
    return float(terms.reward[0]), float(terms.align[0]), float(terms.rec[0])


def actions(n: int, dim: int = 1, scale: float = 0.3) -> np.ndarray:
    return np.random.default_rng(7).uniform(-scale, scale, (n, dim)).astype(np.float32)


def run_episode(env: gym.Env, acts: np.ndarray, seed: int = 3) -> list[tuple]:
    """Step `acts`; per step: (reward, info, the frame the env renders after the step)."""
    env.reset(seed=seed)
    out = []
    for a in acts:
        _, reward, terminated, truncated, info = env.step(a)
        out.append((reward, info, env.render()))
        if terminated or truncated:
            break
    return out


def test_replace_gives_the_server_reward_and_keeps_the_env_reward_in_info(scored):
    from tadpole.client import TadpoleReward

    scorer, client = scored
    acts = actions(8)
    plain = pendulum()
    env = TadpoleReward(pendulum(), PROMPT, client, seed=11)
    try:
        truth = run_episode(plain, acts)
        steps = run_episode(env, acts)
    finally:
        env.close()
        plain.close()
    assert len(steps) == len(truth) >= 3
    for t, ((reward, info, frame), (gt, plain_info, plain_frame)) in enumerate(
        zip(steps, truth, strict=True)
    ):
        seed = frame_seed(11, 0, 0, t)
        text, align, rec = expected(frame, seed, timestep_seed(11, 0, 0))
        assert info["reward_seed"] == seed
        assert info["timestep_seed"] == timestep_seed(11, 0, 0)  # one t for the episode
        assert reward == pytest.approx(text, abs=1e-6)
        assert info["text_reward"] == pytest.approx(text, abs=1e-6)
        assert (info["align"], info["rec"]) == pytest.approx((align, rec), rel=1e-5)
        assert info["gt_reward"] == gt  # the env's own reward, passed through
        assert info["reward_survive"] == plain_info["reward_survive"]  # the env's info too
        np.testing.assert_array_equal(frame, plain_frame)
    assert scorer.shapes == [(1, SIDE, SIDE, 3)] * len(steps)  # one frame per step


def test_add_mode_and_weight(scored):
    from tadpole.client import TadpoleReward

    _, client = scored
    env = TadpoleReward(pendulum(), PROMPT, client, mode="add", weight=0.5, seed=2)
    try:
        steps = run_episode(env, actions(5))
    finally:
        env.close()
    for t, (reward, info, frame) in enumerate(steps):
        text, _, _ = expected(frame, frame_seed(2, 0, 0, t), timestep_seed(2, 0, 0))
        assert reward == pytest.approx(info["gt_reward"] + 0.5 * text, abs=1e-6)
        assert info["gt_reward"] == 1.0  # InvertedPendulum: 1 per step while upright


def test_seeds_are_deterministic_per_episode_and_step(scored):
    from tadpole.client import TadpoleReward

    _, client = scored
    acts = actions(4)
    env = TadpoleReward(pendulum(), PROMPT, client, seed=5)
    again = TadpoleReward(pendulum(), PROMPT, client, seed=5)
    try:
        first = run_episode(env, acts)
        second = run_episode(env, acts)  # episode 1: same frames, other seeds
        replay = run_episode(again, acts)  # a fresh wrapper replays episode 0 exactly
    finally:
        env.close()
        again.close()
    assert [s[0] for s in replay] == [s[0] for s in first]
    assert [s[1]["reward_seed"] for s in second] == [frame_seed(5, 0, 1, t) for t in range(4)]
    assert [s[0] for s in second] != [s[0] for s in first]


def test_one_noise_level_per_episode_by_default_or_one_per_frame(scored):
    """episode (default): every frame of an episode is scored at one t, a new episode gets
    another; frame: t comes from each frame's own seed (no timestep seeds are sent)."""
    from tadpole.client import TadpoleReward

    scorer, client = scored
    acts = actions(4)
    per_episode = TadpoleReward(pendulum(), PROMPT, client, seed=6)
    per_frame = TadpoleReward(pendulum(), PROMPT, client, seed=6, noise_level="frame")
    try:
        first, second = run_episode(per_episode, acts), run_episode(per_episode, acts)
        framewise = run_episode(per_frame, acts)
    finally:
        per_episode.close()
        per_frame.close()
    for episode, steps in enumerate((first, second)):
        assert {s[1]["timestep_seed"] for s in steps} == {timestep_seed(6, 0, episode)}
        for t, (reward, _info, frame) in enumerate(steps):
            text = expected(frame, frame_seed(6, 0, episode, t), timestep_seed(6, 0, episode))[0]
            assert reward == pytest.approx(text, abs=1e-6)
    assert timestep_seed(6, 0, 0) != timestep_seed(6, 0, 1)
    for t, (reward, info, frame) in enumerate(framewise):
        assert "timestep_seed" not in info
        assert reward == pytest.approx(expected(frame, frame_seed(6, 0, 0, t))[0], abs=1e-6)
    # the two draws differ: the same frames and frame seeds, another t
    assert [s[0] for s in framewise] != pytest.approx([s[0] for s in first], abs=1e-6)


def test_camera_and_size_on_a_tadpole_env(scored):
    from tadpole.actor.envs import make_env
    from tadpole.client import TadpoleReward

    scorer, client = scored
    make = lambda **kw: make_env(  # noqa: E731
        "cartpole-swingup", render_size=(SIDE, SIDE), render_quality="fast", **kw
    )
    native = make(camera="lookatcart")
    env = TadpoleReward(make(), PROMPT, client, camera="lookatcart", size=(32, 48))
    try:
        act = np.zeros(1, np.float32)
        native.reset(seed=0)
        native.step(act)
        env.reset(seed=0)
        _, reward, _, _, info = env.step(act)
        view = native.render()
        np.testing.assert_array_equal(env.render(), view)  # the camera was switched natively
    finally:
        env.close()
        native.close()
    assert scorer.shapes == [(1, 32, 48, 3)]  # frames resized to (height, width)
    text, _, _ = expected(prepare_frame(view, (32, 48)), info["reward_seed"], info["timestep_seed"])
    assert reward == pytest.approx(text, abs=1e-6)


def test_vector_env_costs_one_request_per_step(scored):
    from tadpole.client import TadpoleReward, TadpoleVectorReward

    scorer, client = scored
    n, steps = 3, 12
    acts = actions(steps * n, scale=1.0).reshape(steps, n, 1)  # falls over: autoresets happen
    venv = TadpoleVectorReward(
        gym.vector.SyncVectorEnv([pendulum for _ in range(n)]), PROMPT, client, seed=9
    )
    single = TadpoleReward(pendulum(), PROMPT, client, seed=9)
    try:
        venv.reset(seed=3)  # sub-env i gets seed 3 + i
        history = []
        for a in acts:
            _, rewards, terms, truncs, info = venv.step(a)
            history.append((rewards, terms | truncs, info, np.stack(venv.render())))
        reference = run_episode(single, acts[:, 0], seed=3)  # sub-env 0 on its own
    finally:
        venv.close()
        single.close()
    scored_masks = np.array([h[2]["_text_reward"] for h in history])  # (steps, n)
    assert not scored_masks.all(), "expected some autoreset steps"
    requests = scored_masks.any(axis=1).sum()  # a step where every sub-env resets sends none
    assert len(scorer.shapes) - len(reference) == requests >= steps - 1  # ONE per vector step
    sent = scored_masks.sum(axis=1)
    assert [s[0] for s in scorer.shapes[:requests]] == sent[sent > 0].tolist()
    ended = np.zeros(n, bool)
    episode, step = np.zeros(n, int), np.zeros(n, int)
    for rewards, done, info, frames in history:
        for i in range(n):
            if ended[i]:  # NEXT_STEP autoreset: a reset, not a transition
                assert not info["_text_reward"][i] and rewards[i] == 0.0
                assert np.isnan(info["text_reward"][i])
                episode[i] += 1
                step[i] = 0
                continue
            seed, t_seed = frame_seed(9, i, episode[i], step[i]), timestep_seed(9, i, episode[i])
            assert info["reward_seed"][i] == seed and info["timestep_seed"][i] == t_seed
            assert rewards[i] == pytest.approx(expected(frames[i], seed, t_seed)[0], abs=1e-6)
            assert info["gt_reward"][i] == (0.0 if done[i] else 1.0)  # the env's own reward
            step[i] += 1
        ended = done
    first_episode = [h[0][0] for h in history[: len(reference)]]
    assert first_episode == pytest.approx([r[0] for r in reference], abs=1e-6)


class Blank(gym.Env):
    """A minimal rgb_array env with no camera (for the wrapper's argument checks)."""

    metadata = {"render_modes": ["rgb_array"]}
    observation_space = gym.spaces.Discrete(1)
    action_space = gym.spaces.Discrete(1)

    def __init__(self, render_mode="rgb_array"):
        self.render_mode = render_mode

    def reset(self, *, seed=None, options=None):
        return 0, {}

    def step(self, action):
        return 0, 0.0, False, False, {}

    def render(self):
        return np.zeros((8, 8, 3), np.uint8) if self.render_mode == "rgb_array" else None


def test_bad_arguments_fail_clearly(scored):
    from tadpole.client import TadpoleReward, TadpoleVectorReward

    _, client = scored
    cases = {
        "render_mode='rgb_array'": dict(env=Blank(render_mode=None)),
        "mode must be": dict(mode="multiply"),
        "weight must be finite": dict(weight=float("nan")),
        "prompt must be": dict(prompt=" "),
        "no camera to choose": dict(camera=0),
        "size must be positive": dict(size=(0, 4)),
        "seed must be": dict(seed=-1),
        "noise_level must be": dict(noise_level="step"),
        "may not set timestep_seeds": dict(score_options={"timestep_seeds": [1]}),
    }
    for reason, kw in cases.items():
        args = {"env": Blank(), "prompt": PROMPT, "client": client, **kw}
        with pytest.raises(ValueError, match=reason):
            TadpoleReward(args.pop("env"), args.pop("prompt"), args.pop("client"), **args)
    with pytest.raises(RuntimeError, match="reset"):
        TadpoleReward(Blank(), PROMPT, client).step(0)
    env = pendulum()
    try:
        with pytest.raises(ValueError, match="no camera named 'nope'"):
            TadpoleReward(env, PROMPT, client, camera="nope")
    finally:
        env.close()
    same_step = gym.vector.SyncVectorEnv([Blank], autoreset_mode="SameStep")
    with pytest.raises(ValueError, match="SAME_STEP"):
        TadpoleVectorReward(same_step, PROMPT, client)


def test_import_without_gymnasium_is_lazy():
    """`import tadpole.client` must not import gymnasium (the wrappers load it on first use)."""
    import subprocess
    import sys

    code = "import sys, tadpole.client; print('gymnasium' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr


def test_score_options_reach_the_server(scored):
    """score_options (here the contrastive variant) go with every request; terms come back."""
    from tadpole.client import TadpoleReward

    _, client = scored
    options = {"variant": "contrastive", "negative_prompt": "a fallen pole", "noise_samples": 2}
    env = TadpoleReward(pendulum(), PROMPT, client, seed=4, score_options=options)
    try:
        steps = run_episode(env, actions(3))
    finally:
        env.close()
    for reward, info, frame in steps:
        want = client.score(
            frame, PROMPT, [info["reward_seed"]], timestep_seeds=[info["timestep_seed"]], **options
        )
        assert reward == pytest.approx(float(want.rewards[0]), abs=1e-6)
        assert info["rec_negative"] == pytest.approx(float(want.rec_negative[0]), abs=1e-9)


def test_vector_env_with_manual_resets(scored):
    """autoreset_mode DISABLED: reset(options={"reset_mask": ...}) starts those sub-envs anew."""
    from tadpole.client import TadpoleVectorReward

    _, client = scored
    venv = gym.vector.SyncVectorEnv([pendulum, pendulum], autoreset_mode="Disabled")
    env = TadpoleVectorReward(venv, PROMPT, client, seed=1)
    try:
        env.reset(seed=0)
        acts = actions(40, scale=1.0).reshape(20, 2, 1)
        taken = 0
        for a in acts:
            _, rewards, terms, truncs, info = env.step(a)
            taken += 1
            assert info["_text_reward"].all()
            done = terms | truncs
            if done.any():
                break
        assert done.any(), "expected a sub-env to fall over"
        env.reset(options={"reset_mask": done})
        _, _, _, _, info = env.step(np.zeros((2, 1), np.float32))
    finally:
        env.close()
    for i in range(2):
        episode, step = (1, 0) if done[i] else (0, taken)
        assert info["reward_seed"][i] == frame_seed(1, i, episode, step)


@pytest.mark.parametrize("delivery", ["delayed", "episode_end"])
def test_video_wrapper_streams_each_frame_once_and_delivers_every_steps_reward(serve, delivery):
    """Video mode: rewards arrive late (or at the end) but sum to the episode's text return,
    which equals offline scoring of the same frames with the same seed (ScoreClip)."""
    from tadpole.gym import TadpoleVideoReward

    server = serve(video_scorer="mock")
    steps, n, stride = 9, 4, 2
    with RewardClient(f"127.0.0.1:{server.port}") as client:
        env = gym.wrappers.TimeLimit(pendulum(), max_episode_steps=steps)
        env = TadpoleVideoReward(env, PROMPT, client, n=n, stride=stride, delivery=delivery)
        env.reset(seed=3)
        rewards, frames, info, delivered = [], [env.render()], {}, []  # o_0 first
        for t, a in enumerate(actions(steps, scale=0.05)):
            _, reward, terminated, truncated, info = env.step(a)
            rewards.append(reward)
            for step, _ in info.get("final_rewards", []):
                assert step <= t  # a reward is never delivered before its step
                delivered.append(step)
            frames.append(env.render())
            if terminated or truncated:
                break
        assert truncated and len(rewards) == steps
        per_step = info["text_rewards"]
        clip = client.score_clip(
            np.stack(frames), PROMPT, n, stride, seed=video_seed(0, 0, 0), **RESET
        )
        offline = clip.rewards if RESET else clip.rewards[1:]  # see RESET
        np.testing.assert_allclose(per_step, offline, rtol=1e-6)
        np.testing.assert_allclose(sum(rewards), per_step.sum(), rtol=1e-5)
        if delivery == "episode_end":
            assert rewards[:-1] == [0.0] * (steps - 1)
        else:
            assert sorted(delivered) == list(range(steps))  # each step's reward once
            assert rewards[0] == 0.0 and any(
                r != 0.0 for r in rewards[:-1]
            )  # late, not at end only
        env.close()
