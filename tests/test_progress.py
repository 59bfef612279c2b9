"""Progress that tells the truth: the actors' steps as they take them, honest rates, and a
line that says what the learner is doing."""

from __future__ import annotations

from types import SimpleNamespace

import grpc
import numpy as np
import pytest

from tadpole.job.plan import RunConfig, actor_episode_steps
from tadpole.job.progress import learner_doing
from tadpole.learner import metrics
from tadpole.learner.process import LearnConfig, LearnerServer
from tadpole.protos import learner_pb2, learner_pb2_grpc

SMALL = ["seed_steps=40", "batch_size=16", "num_samples=32", "num_elites=4", "iterations=2"]


class Clock:
    """A hand-moved time.monotonic (stands in for the clock only)."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_two_episodes_arriving_together_do_not_make_a_huge_rate(monkeypatch):
    """metrics.csv once read 13931 steps/s for a ~1.5 steps/s run: two episodes a few ms apart
    were divided by those few ms."""
    clock = Clock()
    monkeypatch.setattr(metrics.time, "monotonic", clock)
    rate = metrics._Rate(window_s=60.0)
    clock.now += 170.0
    rate.add(125)
    clock.now += 0.004
    rate.add(125)
    assert rate.steps_per_s() == pytest.approx(250 / 60.0)
    clock.now += 61.0  # nothing for a window: zero, not the last burst's rate
    assert rate.steps_per_s() == 0.0


def test_a_young_learner_divides_by_its_age_not_the_whole_window(monkeypatch):
    clock = Clock()
    monkeypatch.setattr(metrics.time, "monotonic", clock)
    rate = metrics._Rate(window_s=60.0)
    for _ in range(20):  # 1.5 steps/s, one step at a time as the actors take them
        clock.now += 1 / 1.5
        rate.add(1)
    assert rate.steps_per_s() == pytest.approx(1.5)


def test_the_learner_counts_the_actors_steps_before_any_episode_arrives(tmp_path):
    config = LearnConfig(task="cartpole-swingup", run_dir=str(tmp_path / "run"), port=0,
                         set=SMALL, preset="cpu-small", tensorboard=False, train=False,
                         episode_steps=125)  # fmt: skip
    server = LearnerServer(config)
    port = server.start()
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    stub = learner_pb2_grpc.LearnerServiceStub(channel)
    try:
        states = np.zeros((3, 5), "<f4")
        for step in range(4):  # 4 steps of an actor with 3 envs, and one evaluation step
            stub.Act(learner_pb2.ActRequest(actor_id="a", states=states.tobytes(), shape=[3, 5],
                                            env_ids=[0, 1, 2], first=[step == 0] * 3,
                                            explore=True), timeout=60)  # fmt: skip
        one = learner_pb2.ActRequest(
            actor_id="e", states=states[:1].tobytes(), shape=[1, 5], env_ids=[0], first=[True],
            eval=True,
        )  # fmt: skip
        stub.Act(one, timeout=60)
        info = stub.GetInfo(learner_pb2.LearnerInfoRequest(), timeout=5)
    finally:
        channel.close()
        server.stop(0)
    assert (info.env_steps, info.acted_steps) == (0, 12)  # evaluation steps are not training
    assert (info.updates, info.updates_target, info.seed_steps) == (0, 0, 40)
    assert info.episode_steps == 125  # what the actors run, not the task's default 500


@pytest.mark.parametrize(
    ("acted", "updates", "target", "line"),
    [
        (600, 0, 0, "random seeding 600/1000"),
        (1100, 618, 1100, "catch-up updates 618/1100"),
        (1500, 1480, 1500, "updates 1480"),
    ],
)
def test_the_progress_line_says_what_the_learner_is_doing(acted, updates, target, line):
    info = SimpleNamespace(acted_steps=acted, seed_steps=1000, updates=updates,
                           updates_target=target)  # fmt: skip
    assert learner_doing(info) == line


@pytest.mark.parametrize(
    ("settings", "steps"),
    [
        ({}, 125),  # cartpole at TD-MPC's action repeat 8: 1000 simulator steps / 8
        ({"action_repeat": 4}, 250),
        ({"task": "humanoid-stand"}, 150),
        ({"task": "humanoid-stand", "episode_steps": 100}, 100),
        ({"task": "mw-door-open"}, 200),
    ],
)
def test_the_learner_is_told_the_episode_length_the_actors_run(settings, steps):
    assert actor_episode_steps(RunConfig(**settings)) == steps


@pytest.mark.parametrize(
    "task, column",
    [
        ("cartpole-swingup", "gt_return"),
        ("humanoid-stand", "gt_return"),
        ("mw-door-open", "success_rate"),
    ],
)
def test_the_plot_shows_success_only_where_the_task_reports_it(tmp_path, task, column):
    import json

    from tadpole.common.plot import eval_panel, plot

    assert eval_panel(task)[0] == column
    (tmp_path / "learner.json").write_text(
        json.dumps({"tdmpc": {"seed_steps": 100}, "learn": {"task": task}, "prompt": "p"})
    )
    (tmp_path / "metrics.csv").write_text(
        "time,kind,actor_id,episode,env_steps,text_return,gt_return\n"
        "1,train,a,0,100,1.0,10.0\n2,eval,a,0,200,2.0,20.0\n"
    )
    (tmp_path / "eval.csv").write_text(
        "round,source,env_steps,updates,episodes,successes,success_rate,gt_return,text_return,time\n"
        "1,schedule,200,100,3,1,0.3333,20.0,2.0,2\n"
    )
    out = plot(tmp_path)
    assert out is not None and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --- `--resume --steps`: the steps asked for, and notes that are true ------------------------

NOTHING_TRAINED = "env steps end within random seeding (125 steps of random actions): nothing"


def test_the_seeding_note_waits_on_a_resume_for_what_the_learner_holds(tmp_path, capsys):
    """A new run within seeding is told at once; a resume only once its learner says it holds
    no update (the slow test below: the same through real jobs)."""
    from tadpole.job import report
    from tadpole.job.plan import make_plan

    plan = make_plan(RunConfig(scorer="mock", steps=800), cuda=False)
    report.opening(plan, tmp_path / "r", seed_steps=1000)
    assert "nothing is trained" in capsys.readouterr().out
    plan.incarnation = 1  # resumed: not before the learner has told its updates
    report.opening(plan, tmp_path / "r", seed_steps=1000)
    assert "nothing is trained" not in capsys.readouterr().out
    report.seeding_note(800, 1000, updates=106)  # the run: 106 updates held
    assert capsys.readouterr().out == ""
    report.seeding_note(800, 1000, updates=0)
    assert "800 env steps end within random seeding" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_resume_stops_at_the_steps_asked_and_says_only_what_is_true(tmp_path):
    """Real `tadpole run` jobs (mock scorer), resumed as a user does: within seeding a resume
    stops at its --steps (the issue's run went on to the seeding's end), and "nothing is
    trained" is said only while the learner holds no update."""
    import json
    import os
    import subprocess
    import sys

    run_dir = tmp_path / "r"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}

    def job(*argv: str) -> tuple[str, tuple[int, int]]:
        out = subprocess.run([sys.executable, "-m", "tadpole", "run", *argv, "--no-progress"],
                             capture_output=True, text=True, env=env, cwd=tmp_path,
                             timeout=900)  # fmt: skip
        assert out.returncode == 0, out.stdout + out.stderr
        meta = json.loads((run_dir / "checkpoint" / "learner.json").read_text())
        return out.stdout, (meta["env_steps"], meta["updates"])

    first = ["--scorer", "mock", "--steps", "50", "--actors", "1", "--episode-steps", "25",
             "--run-dir", str(run_dir), "--set", *SMALL[1:], "seed_steps=125",
             "eval_episodes=1"]  # fmt: skip
    out, counts = job(*first)
    assert counts == (50, 0) and out.count(NOTHING_TRAINED) == 1, out
    out, counts = job("--resume", str(run_dir), "--steps", "100")
    assert counts == (100, 0), out  # not on to the seeding's 125
    assert out.count(NOTHING_TRAINED) == 1, out  # still true: no update yet
    out, counts = job("--resume", str(run_dir), "--steps", "160")
    assert counts == (160, 160) and NOTHING_TRAINED not in out, out
    out, counts = job("--resume", str(run_dir), "--steps", "100")  # fewer than it holds
    assert counts == (160, 160), out
    assert "note: the run holds 160 env steps already and --steps is 100" in out, out
    assert NOTHING_TRAINED not in out, out  # 160 updates: the run said it here
