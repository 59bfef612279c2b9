"""The runner's child processes: clean starts, parent death, argv from config, thread budgets."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tadpole.actor.config import ActorConfig
from tadpole.common import lifeline
from tadpole.common.threads import budget_for, env_for, parse_budget
from tadpole.job.local import Child, LocalBackend
from tadpole.job.plan import RunConfig, make_plan


def wait_exit(pid: int, timeout: float) -> bool:
    """True once `pid` has exited (a pidfd becomes readable then: no polling, no sleeps)."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return True
    try:
        readable, _, _ = select.select([fd], [], [], timeout)
        return bool(readable)
    finally:
        os.close(fd)


def test_a_child_gets_sigterm_when_its_parent_is_killed():
    """A parent started its child through lifeline.wrap and dies by SIGKILL; the child goes."""
    parent_code = textwrap.dedent("""
        import subprocess, sys
        from tadpole.common import lifeline
        child = [sys.executable, "-c",
                 "import os, signal\\nprint(os.getpid(), flush=True)\\nsignal.pause()"]
        subprocess.Popen(lifeline.wrap(child), process_group=0).wait()
    """)
    parent = subprocess.Popen([sys.executable, "-c", parent_code], stdout=subprocess.PIPE)
    try:
        assert parent.stdout is not None
        child_pid = int(parent.stdout.readline())  # the child runs (its pid, from its stdout)
        parent.send_signal(signal.SIGKILL)
        parent.wait(30)
        assert wait_exit(child_pid, 60), "the child outlived its killed parent"
    finally:
        if parent.poll() is None:
            parent.kill()


def test_lifeline_refuses_an_orphan_and_bad_usage():
    # Parent pid 1 is not this process's parent: the helper exits before exec.
    helper = [sys.executable, "-m", "tadpole.common.lifeline"]
    assert subprocess.run([*helper, "1", "true"]).returncode == 1
    assert subprocess.run([*helper, "x"], capture_output=True).returncode == 2
    missing = subprocess.run(
        lifeline.wrap(["/nonexistent/program"]), capture_output=True, text=True
    )
    assert missing.returncode == 127 and "cannot run /nonexistent/program" in missing.stderr
    with pytest.raises(ValueError):
        lifeline.wrap([])


def test_children_start_without_python_between_fork_and_exec(tmp_path, monkeypatch):
    seen: dict = {}

    class Recorder:
        def __init__(self, argv, **kwargs):
            seen.update(kwargs, argv=argv)
            self.pid = 4242

    monkeypatch.setattr(subprocess, "Popen", Recorder)
    child = Child("x", lambda c: ["prog", "--flag"], tmp_path, env={"OMP_NUM_THREADS": "1"})
    child.start()
    assert "preexec_fn" not in seen and seen["process_group"] == 0
    assert seen["argv"] == lifeline.wrap(["prog", "--flag"])
    assert seen["env"]["OMP_NUM_THREADS"] == "1"


def _run(tmp_path: Path, **config) -> LocalBackend:
    plan = make_plan(RunConfig(scorer="mock", **config), cuda=False)
    run = LocalBackend(plan, tmp_path)
    run.reward_address, run.learner_address = "127.0.0.1:1", "127.0.0.1:2"
    return run


def test_restarts_build_argv_from_the_config_same_port_new_actor_id(tmp_path):
    run = _run(tmp_path)
    server = Child("reward-0", run.server_builder(0), tmp_path)
    assert server.build(server)[server.build(server).index("--port") + 1] == "0"
    server.bound_port = 43210  # what it listened on the first time
    server.restarts = 1
    argv = server.build(server)
    assert argv[argv.index("--port") + 1] == "43210"
    actor = Child("actor-0", run.actor_builder(0), tmp_path)
    assert actor.build(actor)[actor.build(actor).index("--actor-id") + 1] == "actor-0"
    actor.restarts = 2
    argv = actor.build(actor)
    assert argv[argv.index("--actor-id") + 1] == "actor-0~2"
    learner = run.argv.learner(5555, str(tmp_path / "port"))
    assert learner[learner.index("--port") + 1] == "5555"
    assert "train_steps=2000" in learner  # the run's length is the learner's train_steps


def test_the_preset_sets_steps_and_a_bad_set_is_refused_before_start(tmp_path):
    plan = make_plan(RunConfig(scorer="mock"), cuda=False)
    assert plan.config["steps"] == 2000 and plan.eval_episodes == 1  # cpu-small's
    plan = make_plan(RunConfig(scorer="mock", set=["eval_episodes=30"]), cuda=False)
    assert plan.eval_episodes == 30
    with pytest.raises(ValueError, match="TDMPCConfig fields"):
        make_plan(RunConfig(scorer="mock", set=["no_such_key=1"]), cuda=False)
    with pytest.raises(ValueError, match="ROLE=N"):
        make_plan(RunConfig(scorer="mock", threads="gpu=2"), cuda=False)


def test_thread_budgets_from_cores_and_roles(tmp_path):
    two = budget_for(servers=1, actors=2, cores=2)
    assert (two.server, two.learner, two.actor) == (1, 1, 1)
    big = budget_for(servers=1, actors=2, cores=16)
    assert (big.server, big.learner, big.actor) == (7, 7, 1)
    assert big.server + big.learner + 2 * big.actor <= 16
    given = parse_budget("server=3,actor=2", two)
    assert (given.server, given.learner, given.actor) == (3, 1, 2)
    for bad, match in (("server", "ROLE=N"), ("learner=0", ">= 1"), ("gpu=1", "ROLE=N")):
        with pytest.raises(ValueError, match=match):
            parse_budget(bad, two)
    assert env_for(2) == {"OMP_NUM_THREADS": "2", "MKL_NUM_THREADS": "2",
                          "OPENBLAS_NUM_THREADS": "2"}  # fmt: skip
    run_threads = _run(tmp_path, threads="learner=2").threads
    assert run_threads.learner == 2 and "--threads learner=2" in run_threads.describe()


@pytest.mark.parametrize("level", ["episode", "frame"])
def test_the_runs_noise_level_reaches_every_actor(tmp_path, level):
    from tadpole.config import parse

    run = _run(tmp_path, noise_level=level)
    argv = run.argv.actor(0, "127.0.0.1:1", "127.0.0.1:2")
    module = argv.index("tadpole.actor.process")
    actor = parse(ActorConfig, argv[module + 1 :], prog="tadpole actor")
    assert actor.noise_level == level
