"""The CLIP baseline (VLM-RM's reward): the formula against a plain reference, the tiny random
CLIP built offline, and the scorer behind the real gRPC and HTTP servers."""

from __future__ import annotations

import base64

import grpc
import httpx
import numpy as np
import pytest
import torch

from tadpole.client import RewardClient
from tadpole.protos import reward_pb2
from tadpole.server.clip import ClipScorer, make_tiny_clip, vlmrm_reward
from tadpole.server.models import ModelNotFoundError
from tadpole.server.scorer import ScoreJob


def reference_vlmrm(x, g, b, alpha):
    """VLM-RM's formula as the paper writes it, with an explicit projection matrix.

    R = 1 - 1/2 || (alpha P + (1 - alpha) I)(x - g) ||^2, x, g, b normalised, P the orthogonal
    projection onto span(g - b) = d d^T / (d^T d).
    """
    x = np.asarray(x, np.float64)
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    g = np.asarray(g, np.float64) / np.linalg.norm(g)
    b = np.asarray(b, np.float64) / np.linalg.norm(b)
    d = (g - b)[:, None]  # (D, 1)
    proj = (d @ d.T) / float((d.T @ d)[0, 0])
    m = alpha * proj + (1 - alpha) * np.eye(len(g))
    return np.array([1 - 0.5 * np.sum((m @ (xi - g)) ** 2) for xi in x])


@pytest.mark.parametrize("alpha", [0.0, 0.25, 0.5, 1.0])
def test_the_reward_is_vlmrms_formula(alpha):
    rng = np.random.default_rng(int(alpha * 100))
    x, g, b = rng.normal(size=(7, 16)), rng.normal(size=16), rng.normal(size=16)
    got = vlmrm_reward(torch.tensor(x), torch.tensor(g), torch.tensor(b), alpha).numpy()
    np.testing.assert_allclose(got, reference_vlmrm(x, g, b, alpha), rtol=1e-5, atol=1e-6)


def test_alpha_zero_is_cosine_similarity_and_a_goal_equal_to_its_baseline_has_no_line():
    rng = np.random.default_rng(1)
    x, g = rng.normal(size=(5, 8)), rng.normal(size=8)
    xn, gn = x / np.linalg.norm(x, axis=1, keepdims=True), g / np.linalg.norm(g)
    plain = vlmrm_reward(torch.tensor(x), torch.tensor(g), torch.tensor(-g), 0.0).numpy()
    np.testing.assert_allclose(plain, xn @ gn, rtol=1e-5)
    same = vlmrm_reward(torch.tensor(x), torch.tensor(g), torch.tensor(2 * g), 0.5).numpy()
    np.testing.assert_allclose(same, 1 - 0.5 * 0.25 * ((xn - gn) ** 2).sum(1), rtol=1e-5)


@pytest.fixture(scope="module")
def tiny_clip(tmp_path_factory) -> str:
    return str(make_tiny_clip(tmp_path_factory.mktemp("tiny-clip")))


@pytest.fixture(scope="module")
def clip_scorer(tiny_clip) -> ClipScorer:
    return ClipScorer(tiny_clip, baseline="a cart", alpha=0.5, device="cpu")


def test_the_scorer_gives_the_reference_reward_of_its_own_embeddings(clip_scorer, frames):
    job = ScoreJob(frames, "a pole upright", np.zeros(len(frames), np.uint64))
    terms = clip_scorer.score([job])[0]
    x = clip_scorer.embed_images([frames]).numpy()
    g = clip_scorer.embed_text("a pole upright").numpy()
    b = clip_scorer.embed_text("a cart").numpy()
    np.testing.assert_allclose(terms.reward, reference_vlmrm(x, g, b, 0.5), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(terms.align, x @ g, rtol=1e-5, atol=1e-6)
    assert (terms.rec == 0).all() and (terms.timesteps == 0).all()


def test_a_frame_scores_the_same_alone_or_in_any_batch(clip_scorer, frames):
    seeds = np.zeros(len(frames), np.uint64)
    together = clip_scorer.score([ScoreJob(frames, "a pole upright", seeds)])[0].reward
    alone = [
        clip_scorer.score([ScoreJob(frames[i : i + 1], "a pole upright", seeds[:1])])[0].reward[0]
        for i in range(len(frames))
    ]
    assert np.array_equal(together, np.array(alone, np.float32))


def test_a_contrastive_request_uses_its_negative_prompt_as_the_baseline(clip_scorer, frames):
    seeds = np.zeros(len(frames), np.uint64)
    job = ScoreJob(
        frames, "a pole upright", seeds, variant="contrastive", negative_prompt="a fallen pole"
    )
    got = clip_scorer.score([job])[0].reward
    x = clip_scorer.embed_images([frames]).numpy()
    g, b = (clip_scorer.embed_text(p).numpy() for p in ("a pole upright", "a fallen pole"))
    np.testing.assert_allclose(got, reference_vlmrm(x, g, b, 0.5), rtol=1e-5, atol=1e-6)


def test_frames_of_any_size_are_resized_and_centre_cropped(clip_scorer):
    wide = np.random.default_rng(3).integers(0, 256, (2, 48, 96, 3), np.uint8)
    assert clip_scorer.pixels(wide).shape == (2, 3, 32, 32)


def test_a_missing_model_is_one_line_saying_how_to_get_it(tmp_path):
    with pytest.raises(ModelNotFoundError, match="hf download"):
        ClipScorer("nobody/no-such-clip", device="cpu")
    with pytest.raises(ModelNotFoundError, match="does not exist"):
        ClipScorer(str(tmp_path / "absent"), device="cpu")


def test_bad_alpha_and_a_too_long_baseline_are_refused(tiny_clip):
    with pytest.raises(ValueError, match="alpha"):
        ClipScorer(tiny_clip, alpha=1.5, device="cpu")
    with pytest.raises(ValueError, match="tokens"):
        ClipScorer(tiny_clip, baseline="x" * 200, device="cpu")


def test_clip_through_grpc_and_http(serve, tiny_clip, clip_scorer, frames):
    from tadpole.server.http import HttpServer, create_app

    server = serve(
        scorer="clip",
        clip_model=tiny_clip,
        clip_baseline="a cart",
        clip_alpha=0.5,
        device="cpu",
        max_message_mb=1.0,
    )
    want = clip_scorer.score([ScoreJob(frames, "a pole upright", np.zeros(8, np.uint64))])[0]
    with RewardClient(f"127.0.0.1:{server.port}") as client:
        info = client.info()
        assert (info.scorer, info.prediction_type) == ("clip", "none")
        got = client.score(frames, "a pole upright", seeds=list(range(8)))
        np.testing.assert_allclose(got.rewards, want.reward, rtol=1e-6)
        with pytest.raises(grpc.RpcError) as e:
            client.score(frames, "x" * 400)  # over CLIP's 77 tokens: refused, never cut
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "tokens" in e.value.details()
        big = np.zeros((1, 1024, 1024, 3), np.uint8)  # 3 MiB: over the 1 MiB message limit
        with pytest.raises(grpc.RpcError) as e:
            client.stub.Score(
                reward_pb2.ScoreRequest(prompt="p", frames=big.tobytes(), shape=list(big.shape)),
                timeout=60,
            )
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    app = create_app(lambda: server.core)
    with HttpServer(app) as http:
        body = {
            "prompt": "a pole upright",
            "frames": base64.b64encode(frames.tobytes()).decode(),
            "shape": list(frames.shape),
        }
        url = f"http://127.0.0.1:{http.port}/v1/score"
        r = httpx.post(url, json=body, timeout=60)
        assert r.status_code == 200, r.text
        np.testing.assert_allclose(r.json()["rewards"], want.reward, rtol=1e-6)
        long = httpx.post(url, json={**body, "prompt": "x" * 400}, timeout=60)
        assert long.status_code == 422 and "tokens" in long.json()["detail"]
        frames_b64 = base64.b64encode(big.tobytes()).decode()
        oversized = {**body, "frames": frames_b64, "shape": list(big.shape)}
        assert httpx.post(url, json=oversized, timeout=60).status_code == 413


def test_the_gym_wrapper_gets_the_clip_reward_of_each_rendered_frame(serve, tiny_clip):
    """`TadpoleReward` on a real MuJoCo env against a clip server: each step's reward is the
    VLM-RM reward of the frame the env renders (no noise: seeds do not matter)."""
    pytest.importorskip("gymnasium")
    from tadpole.actor import rendering

    rendering.ensure_gl_backend()
    import gymnasium as gym

    from tadpole.client import TadpoleReward

    server = serve(scorer="clip", clip_model=tiny_clip, clip_baseline="a cart", device="cpu")
    scorer = ClipScorer(tiny_clip, baseline="a cart", alpha=0.5, device="cpu")
    env = TadpoleReward(
        gym.make("InvertedPendulum-v5", render_mode="rgb_array", width=48, height=48),
        "a pole upright",
        RewardClient(f"127.0.0.1:{server.port}"),
        seed=3,
    )
    try:
        env.reset(seed=3)
        for a in np.linspace(-0.2, 0.2, 4, dtype=np.float32):
            _, reward, _, _, info = env.step(np.array([a]))
            frame = env.render()
            want = scorer.score([ScoreJob(frame[None], "a pole upright", np.zeros(1, np.uint64))])
            assert reward == pytest.approx(float(want[0].reward[0]), abs=1e-6)
            assert info["align"] == pytest.approx(float(want[0].align[0]), abs=1e-6)
            assert info["rec"] == 0.0
    finally:
        env.close()


def test_tadpole_run_scorer_clip_serves_the_clip_model(tmp_path, tiny_clip):
    """`tadpole run --scorer clip --model DIR`: the reward servers run `--scorer clip
    --clip-model DIR`; a missing CLIP folder is refused before anything starts."""
    from tadpole.job.argv import JobArgv
    from tadpole.job.checks import check_config
    from tadpole.job.plan import RunConfig, make_plan

    plan = make_plan(RunConfig(scorer="clip", model=tiny_clip), cuda=False)
    argv = JobArgv(plan, tmp_path).server(0, 1, str(tmp_path / "port"))
    assert argv[argv.index("--scorer") + 1] == "clip"
    assert argv[argv.index("--clip-model") + 1] == tiny_clip and "--model" not in argv
    with pytest.raises(ModelNotFoundError, match="make-tiny-model DIR --clip"):
        check_config(RunConfig(scorer="clip", model=str(tmp_path / "absent")))
    with pytest.raises(ValueError, match="no --video counterpart"):
        make_plan(RunConfig(scorer="clip", model=tiny_clip, video=True), cuda=False)


def test_tadpole_run_passes_vlmrms_baseline_and_alpha_to_the_clip_server(tmp_path, tiny_clip):
    """`tadpole run --scorer clip --clip-baseline TEXT --clip-alpha A`: serve's own parser reads
    them from the server's argv (JobArgv: the local and the Ray backend), with the run.json
    round trip; unset, the server keeps its defaults; a bad alpha or a pointwise normalisation
    (VLM-RM's reward has none) is refused in one line."""
    import dataclasses
    import json

    from tadpole.common.serve_config import ServeConfig
    from tadpole.config import parse
    from tadpole.job.argv import JobArgv
    from tadpole.job.checks import check_config
    from tadpole.job.plan import Plan, RunConfig, make_plan

    def served(*flags: str) -> ServeConfig:
        config = parse(RunConfig, ["--scorer", "clip", "--model", tiny_clip, *flags], prog="run")
        check_config(config)
        plan = make_plan(config, cuda=False)
        plan = Plan(**json.loads(json.dumps(dataclasses.asdict(plan))))
        argv = JobArgv(plan, tmp_path).server(0, 1, "-")
        return parse(ServeConfig, argv[argv.index("serve") + 1 :], prog="tadpole serve")

    serve = served("--clip-baseline", "a cart", "--clip-alpha", "0.25", "--reward-norm", "minmax")
    assert (serve.scorer, serve.clip_model) == ("clip", tiny_clip)
    assert (serve.clip_baseline, serve.clip_alpha) == ("a cart", 0.25)
    assert serve.normalization == "symlog"  # not asked for direct: VLM-RM's reward has no f
    unset, default = served(), ServeConfig()
    assert (unset.clip_baseline, unset.clip_alpha) == (default.clip_baseline, default.clip_alpha)
    assert served("--clip-alpha", "0").clip_alpha == 0.0  # plain CLIP: 0 is a value, not unset
    with pytest.raises(ValueError, match=r"^--clip-alpha 1.5: must be in \[0, 1\]$"):
        served("--clip-alpha", "1.5")
    with pytest.raises(ValueError, match="VLM-RM's \\(clip\\) has none"):
        served("--normalization", "direct")


@pytest.mark.slow  # a real `tadpole run` (server, learner, actor processes)
@pytest.mark.timeout(900)
def test_a_tadpole_run_on_the_clip_scorer_stores_the_clip_rewards(tmp_path, tiny_clip):
    """A short real `tadpole run --scorer clip`: the first training episode's stored text
    rewards are the tiny CLIP's VLM-RM rewards of its re-rendered frames, with the baseline
    and alpha given to `tadpole run`."""
    import os
    import subprocess
    import sys

    from tadpole.actor.envs import make_env
    from tadpole.job.plan import default_action_repeat
    from tadpole.learner.episode_log import EpisodeLog

    task, run_dir = "cartpole-swingup", tmp_path / "run"
    argv = [sys.executable, "-m", "tadpole", "run", "--scorer", "clip", "--model", tiny_clip,
            "--task", task, "--steps", "80", "--actors", "1", "--episode-steps", "40",
            "--run-dir", str(run_dir), "--no-progress", "--set", "seed_steps=80",
            "batch_size=32", "num_samples=64", "num_elites=8", "iterations=2",
            "updates_per_step=0.25", "eval_freq=40", "eval_episodes=1",
            "--clip-baseline", "a cart", "--clip-alpha", "0.25"]  # fmt: skip
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    done = subprocess.run(argv, capture_output=True, text=True, timeout=800, env=env)
    assert done.returncode == 0, done.stdout + done.stderr
    episodes = [ep for ep in EpisodeLog(run_dir / "episodes.log", readonly=True) if not ep.eval]
    first = next(ep for ep in episodes if ep.episode == 0)
    sim = make_env(task, seed=first.seed, render_size=64, render_quality="fast",
                   action_repeat=default_action_repeat(task))  # fmt: skip
    sim.reset(seed=first.seed)
    frames = []
    for action in first.action:
        sim.step(action)
        frames.append(sim.render_views()[0])
    sim.close()
    # the run's server: --clip-baseline "a cart" --clip-alpha 0.25 from `tadpole run`
    scorer = ClipScorer(tiny_clip, baseline="a cart", alpha=0.25, device="cpu")
    job = ScoreJob(np.stack(frames), first.prompt, np.zeros(len(frames), np.uint64))
    want = scorer.score([job])[0].reward
    np.testing.assert_allclose(first.text_reward, want, rtol=1e-5, atol=1e-6)
    for other in (ClipScorer(tiny_clip, device="cpu"),  # the defaults: baseline "", alpha 0.5
                  ClipScorer(tiny_clip, baseline="a cart", device="cpu")):  # fmt: skip
        assert np.abs(other.score([job])[0].reward - want).max() > 1e-4  # told apart
    # the run folder is a prompt lab source: its eval videos with their logged returns
    from tadpole.prompts import load_source, main

    logged = {f"{ep.actor_id}-episode{ep.episode:06d}": ep.gt_return for ep in
              EpisodeLog(run_dir / "episodes.log", readonly=True) if ep.eval}  # fmt: skip
    lab = load_source(str(run_dir))
    assert lab and {e.name: e.gt_return for e in lab} == {e.name: logged[e.name] for e in lab}
    out = tmp_path / "lab"
    args = [str(run_dir), "--prompt", "a pole upright", "--scorer", "clip", "--model", tiny_clip]
    assert main([*args, "--device", "cpu", "--out", str(out)]) == 0
    assert (out / "prompts.csv").read_text().count("\n") == 2 and (out / "prompts.png").exists()
