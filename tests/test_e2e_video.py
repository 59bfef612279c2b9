"""Video-TADPoLe end to end, as real processes: `tadpole run --video --scorer mock` with a
reward server (mock image and video scorers), 2 actors and a learner, the reward server killed
once mid-run. Every episode must arrive exactly once, each with the rewards that scoring the
same episode offline (`score_clip`, same seed) gives."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_e2e import logged_steps, wait_for  # the e2e helpers, shared

pytestmark = pytest.mark.slow

TASK = "cartpole-swingup"
EPISODE_STEPS = 20
WINDOW = 4


def run_argv(run_dir: Path, steps: int) -> list[str]:
    return [sys.executable, "-m", "tadpole", "run", "--video", "--video-window", str(WINDOW),
            "--scorer", "mock", "--task", TASK, "--steps", str(steps), "--actors", "2",
            "--episode-steps", str(EPISODE_STEPS), "--checkpoint-every", "80",
            "--run-dir", str(run_dir), "--no-progress", "--set", "seed_steps=40",
            "batch_size=16", "num_samples=32", "num_elites=4", "iterations=1",
            "updates_per_step=0.25", "eval_freq=100000", "eval_episodes=1"]  # fmt: skip


def actor_seed(actor_id: str) -> int:
    """The --seed `tadpole run` gives an actor (run seed 0, first incarnation)."""
    return 17 * int(actor_id.split("-")[1].split("~")[0].split(".")[0])


def rerender(ep) -> np.ndarray:
    """o_0 and the frame after each step, replayed from the episode's seed and actions."""
    from tadpole.actor.envs import make_env
    from tadpole.job.plan import default_action_repeat

    env = make_env(
        TASK,
        seed=ep.seed,
        render_size=64,
        render_quality="fast",
        action_repeat=default_action_repeat(TASK),
    )
    try:
        obs, _ = env.reset(seed=ep.seed)  # each episode its own reset seed
        np.testing.assert_allclose(obs, ep.obs[0], rtol=1e-6)
        frames = [env.render_views()[0]]
        for action in ep.action:
            env.step(action)
            frames.append(env.render_views()[0])
        return np.stack(frames)
    finally:
        env.close()


@pytest.mark.timeout(1200)  # a guard against a hang on a loaded machine, not a speed bound
def test_video_run_delivers_every_episode_once_with_the_offline_clip_rewards(tmp_path, serve):
    from test_e2e import check_exactly_once

    from tadpole.client import RewardClient
    from tadpole.common.seeds import video_seed
    from tadpole.protos import video_pb2

    run_dir = tmp_path / "run"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.Popen(
        run_argv(run_dir, 160), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env=env,
    )  # fmt: skip
    try:
        wait_for(lambda: logged_steps(run_dir) >= 2 * EPISODE_STEPS, 300, "the first episodes")
        os.kill(int((run_dir / "logs" / "reward-0.pid").read_text()), signal.SIGKILL)
        out, _ = proc.communicate(timeout=900)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert "reward-0 exited with code -9; restarting" in out
    episodes = check_exactly_once(run_dir)
    train = [ep for ep in episodes if not ep.eval]
    assert sum(ep.steps for ep in train) >= 160
    assert all(ep.steps == EPISODE_STEPS for ep in episodes)
    actor_log = (run_dir / "logs" / "actor-0.log").read_text()
    assert f"video windows n={WINDOW} stride=1" in actor_log
    # Offline: score each training episode's re-rendered clip on a fresh mock server.
    server = serve(scorer="mock", video_scorer="mock")
    # Without an alignment field ScoreClip scores the same windows labelled "step" (o_0 has
    # its own reward): the reset alignment's rewards are those of frames 1..T.
    options = {}
    if "alignment" in video_pb2.ScoreClipRequest.DESCRIPTOR.fields_by_name:
        options["alignment"] = "reset"
    with RewardClient(f"127.0.0.1:{server.port}") as client:
        for ep in train:
            seed = video_seed(actor_seed(ep.actor_id), ep.actor_id, ep.episode)
            clip = client.score_clip(rerender(ep), ep.prompt, WINDOW, 1, seed=seed, **options)
            offline = clip.rewards if options else clip.rewards[1:]
            np.testing.assert_allclose(ep.text_reward, offline, rtol=1e-6, err_msg=ep.actor_id)
