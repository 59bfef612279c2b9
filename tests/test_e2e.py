"""End to end, as real processes: `tadpole run` with a reward server, 2 actors and a learner.

The mock scorer stands in for the diffusion model (it computes through the same reward math);
everything else is the real thing: MuJoCo, gRPC over loopback sockets, the episode log, TD-MPC.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from tadpole.learner.episode_log import EpisodeLog

pytestmark = pytest.mark.slow

TASK = "cartpole-swingup"
EPISODE_STEPS = 40


def run_argv(run_dir: Path, steps: int) -> list[str]:
    return [sys.executable, "-m", "tadpole", "run", "--scorer", "mock", "--task", TASK,
            "--steps", str(steps), "--actors", "2", "--episode-steps", str(EPISODE_STEPS),
            "--checkpoint-every", "80", "--run-dir", str(run_dir),
            "--no-progress", "--set", "seed_steps=80", "batch_size=32", "num_samples=64",
            "num_elites=8", "iterations=2", "updates_per_step=0.25", "eval_freq=160",
            "eval_episodes=1"]  # fmt: skip


def start(run_dir: Path, steps: int) -> subprocess.Popen[str]:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.Popen(
        run_argv(run_dir, steps), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env=env,
    )  # fmt: skip


def delivered(run_dir: Path) -> dict[str, int]:
    """What each actor says it delivered (acknowledged by the learner), from its log file.

    A restarted actor appends to the same log under the id `NAME~k`; counts are per NAME.
    """
    counts: dict[str, int] = {}
    for log in (run_dir / "logs").glob("*.log"):
        found = re.findall(r"tadpole actor: stopped: .*?(\d+) delivered", log.read_text())
        if found:
            counts[log.stem] = sum(int(n) for n in found)
    return counts


def check_exactly_once(run_dir: Path) -> list:
    episodes = list(EpisodeLog(run_dir / "episodes.log", readonly=True))
    by_actor: dict[str, list[int]] = defaultdict(list)
    for ep in episodes:
        by_actor[ep.actor_id].append(ep.episode)
    for actor, numbers in by_actor.items():  # no gaps, no repeats: nothing lost or doubled
        assert sorted(numbers) == list(range(len(numbers))), (actor, numbers)
    said = delivered(run_dir)
    assert {"actor-0", "actor-1"} <= set(said), said
    for name, count in said.items():
        logged = sum(len(v) for k, v in by_actor.items() if k.split("~")[0] == name)
        assert logged == count, (name, count, dict(by_actor))
    return episodes


def check_rewards_are_the_servers(ep) -> None:
    """Replay the episode in MuJoCo, re-render it, and score it: the stored rewards match."""
    from tadpole.actor.envs import make_env
    from tadpole.common.seeds import frame_seed, timestep_seed
    from tadpole.job.plan import default_action_repeat
    from tadpole.server.mock import MockScorer
    from tadpole.server.scorer import ScoreJob

    env = make_env(
        TASK,
        seed=ep.seed,
        render_size=64,
        render_quality="fast",
        action_repeat=default_action_repeat(TASK),
    )
    env.reset(seed=ep.seed)
    frames = []
    for action in ep.action:
        env.step(action)
        frames.append(env.render_views()[0])
    env.close()
    seeds = np.array(
        [frame_seed(0, ep.actor_id, ep.episode, t, 0) for t in range(ep.steps)],  # actor-0: seed 0
        np.uint64,
    )
    episode_t = np.full(ep.steps, timestep_seed(0, ep.actor_id, ep.episode), np.uint64)
    job = ScoreJob(np.stack(frames), ep.prompt, seeds, timestep_seeds=episode_t)  # one t/episode
    terms = MockScorer().score([job])[0]
    np.testing.assert_allclose(ep.text_reward, terms.reward, rtol=1e-5, atol=1e-6)


def test_a_full_run_delivers_every_episode_once_with_the_servers_rewards(tmp_path):
    run_dir = tmp_path / "run"
    proc = start(run_dir, steps=240)
    out, _ = proc.communicate(timeout=400)
    assert proc.returncode == 0, out
    episodes = check_exactly_once(run_dir)
    train = [ep for ep in episodes if not ep.eval]
    assert sum(ep.steps for ep in train) >= 240
    assert all(ep.steps == EPISODE_STEPS for ep in episodes)
    first = next(ep for ep in train if ep.actor_id == "actor-0" and ep.episode == 0)
    check_rewards_are_the_servers(first)
    assert (run_dir / "checkpoint" / "learner.json").exists()
    videos = list((run_dir / "videos").glob("*.mp4"))
    assert videos and all(v.stat().st_size > 1000 for v in videos)
    assert (run_dir / "plot.png").stat().st_size > 10_000
    assert "evaluation episodes" in out
    for pid_file in (run_dir / "logs").glob("*.pid"):  # every process has exited
        pid = int(pid_file.read_text())
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


def wait_for(predicate, timeout: float, what: str) -> None:
    until = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < until, f"timed out waiting for {what}"
        time.sleep(0.2)


def logged_steps(run_dir: Path) -> int:
    try:
        log = EpisodeLog(run_dir / "episodes.log", readonly=True)
    except OSError:
        return 0
    steps = log.steps
    log.close()
    return steps


def test_killed_reward_server_and_learner_are_restarted_and_nothing_is_lost(tmp_path):
    run_dir = tmp_path / "run"
    proc = start(run_dir, steps=480)
    try:
        wait_for(lambda: logged_steps(run_dir) >= 80, 300, "the first episodes")
        reward_pid = int((run_dir / "logs" / "reward-0.pid").read_text())
        os.kill(reward_pid, signal.SIGKILL)
        wait_for(lambda: logged_steps(run_dir) >= 200, 300, "episodes after the reward restart")
        learner_pid = int((run_dir / "logs" / "learner.pid").read_text())
        os.kill(learner_pid, signal.SIGKILL)
        out, _ = proc.communicate(timeout=400)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert "reward-0 exited with code -9; restarting" in out
    assert "learner exited with code -9; restarting" in out
    episodes = check_exactly_once(run_dir)
    assert sum(ep.steps for ep in episodes if not ep.eval) >= 480
    resumed = (run_dir / "logs" / "learner.log").read_text()
    assert resumed.count("tadpole learn: cartpole-swingup on") == 2


def test_ctrl_c_stops_everything_cleanly_and_resume_finishes_the_run(tmp_path):
    run_dir = tmp_path / "run"
    proc = start(run_dir, steps=2000)
    try:
        wait_for(lambda: logged_steps(run_dir) >= 80, 300, "the first episodes")
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, out
    assert "interrupted; stopping cleanly" in out
    for pid_file in (run_dir / "logs").glob("*.pid"):  # nothing orphaned
        with pytest.raises(ProcessLookupError):
            os.kill(int(pid_file.read_text()), 0)
    assert (run_dir / "checkpoint" / "learner.json").exists()
    before = check_exactly_once(run_dir)
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    resumed = subprocess.run(
        [sys.executable, "-m", "tadpole", "run", "--resume", str(run_dir), "--steps", "240"],
        capture_output=True, text=True, timeout=400, env=env,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    after = check_exactly_once(run_dir)
    assert len(after) > len(before)
    assert {ep.actor_id for ep in after} >= {"actor-0.r1", "actor-1.r1"}  # new ids on resume
    assert sum(ep.steps for ep in after if not ep.eval) >= 240
