"""One job definition, two backends: both pass the same job tests (the final evaluation's
episode count, resume with flags, "done" meaning the learner's updates are done), and the
driver's parts (counts, resume merge, waits, progress, plot) are checked on their own."""

from __future__ import annotations

import csv
import dataclasses
import fcntl
import json
import os
import pty
import struct
import subprocess
import sys
import termios
import threading
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from test_ray import ray_cluster  # noqa: F401 - the two-node Ray cluster of tests/test_ray.py

from tadpole.common.episodes import Episode
from tadpole.common.plot import eval_points, plot, trend_segments
from tadpole.job import report
from tadpole.job import run as job_run
from tadpole.job.backend import Interrupted
from tadpole.job.local import ChildFailed, LocalBackend
from tadpole.job.plan import MAX_RESTARTS, Plan, RunConfig, make_plan, resume_plan
from tadpole.job.progress import Progress, terminal_columns
from tadpole.learner import budget

SMALL = ["seed_steps=125", "batch_size=16", "num_samples=32", "num_elites=4", "iterations=2",
         "eval_episodes=2"]  # fmt: skip


# --- the same job on both backends ---------------------------------------------------------


@pytest.fixture(params=["local", "ray"])
def backend(request) -> tuple[list[str], dict[str, str]]:
    """(extra `tadpole run` flags, environment) of each backend; Ray on the two-node cluster
    of tests/test_ray.py (its `ray_cluster` fixture: its own token, ports and temp dir)."""
    if request.param == "local":
        return [], {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    pytest.importorskip("ray")
    local = request.getfixturevalue("ray_cluster")
    return ["--ray", local.address], local.env


def zero_column_pty() -> tuple[int, int]:
    """(master, slave) of a pseudo-terminal that reports 0 columns (CI, `docker exec -t`)."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 0, 0, 0))
    return master, slave


def tadpole_run(argv: list[str], env: dict[str, str]) -> tuple[int, str, str]:
    """`tadpole run ARGV` with its stderr on a 0-column terminal: (code, stdout, terminal)."""
    master, slave = zero_column_pty()
    seen: list[bytes] = []

    def drain() -> None:
        while True:
            try:
                chunk = os.read(master, 4096)
            except OSError:
                return
            if not chunk:
                return
            seen.append(chunk)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    try:
        out = subprocess.run([sys.executable, "-m", "tadpole", "run", *argv], env=env,
                             stdout=subprocess.PIPE, stderr=slave, text=True,
                             timeout=1500)  # fmt: skip
    finally:
        os.close(slave)
        reader.join(30)
        os.close(master)
    return out.returncode, out.stdout, b"".join(seen).decode(errors="replace")


def learner_meta(run_dir: Path) -> dict:
    return json.loads((run_dir / "checkpoint" / "learner.json").read_text())


def rounds(run_dir: Path, source: str) -> list[dict[str, str]]:
    with open(run_dir / "eval.csv", newline="") as f:
        return [r for r in csv.DictReader(f) if r["source"] == source]


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_both_backends_end_when_the_learner_is_done_evaluate_and_resume_with_flags(
    backend, tmp_path
):
    extra, env = backend
    run_dir = tmp_path / "run"
    first = ["--scorer", "mock", "--steps", "200", "--actors", "2", "--run-dir", str(run_dir),
             "--set", *SMALL, *extra]  # fmt: skip
    code, out, terminal = tadpole_run(first, env)
    assert code == 0, out + terminal
    # "done" is the learner's: the steps asked for, not one more, and every update they owe
    meta = learner_meta(run_dir)
    assert (meta["env_steps"], meta["updates"]) == (200, 200), out
    assert "training done: 200 env steps, 200 updates" in out
    # the final evaluation's episode count is the plan's (eval_episodes=2) on every backend
    (final,) = rounds(run_dir, "eval.r0")
    assert final["episodes"] == "2", out
    # a 0-column terminal gets plain progress lines, not a bar that prints nothing
    assert "tadpole run: " in out and " env steps | episodes " in out, out
    assert "\r" not in terminal.replace("\r\n", "\n"), terminal  # no bar redrawn in place

    again = ["--resume", str(run_dir), "--steps", "300", "--actors", "1", *extra]
    code, out, terminal = tadpole_run(again, env)
    assert code == 0, out + terminal
    assert "resume: --actors 1 from the command line" in out, out
    assert "resume: --steps 300 from the command line" in out, out
    assert json.loads((run_dir / "run.json").read_text())["config"]["actors"] == 1
    assert (run_dir / "logs" / "actor-0.r1.log").exists() and not (
        run_dir / "logs" / "actor-1.r1.log"
    ).exists()
    meta = learner_meta(run_dir)
    assert (meta["env_steps"], meta["updates"]) == (300, 300), out
    (final,) = rounds(run_dir, "eval.r1")
    assert final["episodes"] == "2", out

    refused = ["--resume", str(run_dir), "--task", "humanoid-stand", *extra]
    code, out, terminal = tadpole_run(refused, env)
    assert code == 2 and out == "", out
    lines = [ln for ln in terminal.splitlines() if ln.strip()]
    assert lines == [
        "tadpole run: --task cannot change on resume: the run's replay, checkpoint and "
        "episode log are this task's (start a new run)"
    ], terminal


# --- counts and resume, before anything starts ---------------------------------------------


@pytest.mark.parametrize(
    "flags",
    [["--actors", "0"], ["--steps", "0"], ["--envs-per-actor", "0"], ["--reward-replicas", "0"],
     ["--checkpoint-every", "0"], ["--episode-steps", "0"], ["--start-timeout-s", "0"]],
)  # fmt: skip
def test_every_count_is_refused_in_one_line_and_leaves_no_run_folder(
    flags, tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)
    assert job_run.main(["--scorer", "mock", *flags]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1, err
    assert err.startswith(f"tadpole run: {flags[0]} 0: must be at least 1") or (
        err.startswith(f"tadpole run: {flags[0]} 0: must be above 0")
    ), err
    assert list(tmp_path.iterdir()) == []


def saved_run(tmp_path: Path, **config) -> Path:
    plan = make_plan(RunConfig(scorer="mock", **config), cuda=False)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "run.json").write_text(json.dumps(dataclasses.asdict(plan)))
    return run_dir


def test_resume_merges_the_flags_given_and_they_win(tmp_path, capsys):
    run_dir = saved_run(tmp_path, steps=300, actors=2, set=["seed_steps=100"])
    argv = ["--resume", str(run_dir), "--steps=500", "--actors", "3", "--set", "eval_episodes=4",
            "--no-progress", "--seed", "0"]  # fmt: skip
    plan = resume_plan(run_dir, argv, cuda=False)
    c = plan.config
    assert (c["steps"], c["actors"], c["progress"]) == (500, 3, False)
    assert c["set"] == ["seed_steps=100", "eval_episodes=4"]  # the new items last: they win
    assert plan.eval_episodes == 4 and plan.incarnation == 1
    assert plan.changed == ["actors", "progress", "set", "steps"]  # --seed 0 is no change
    report.opening(plan, run_dir, seed_steps=100)
    out = capsys.readouterr().out
    assert "tadpole run: resume: --actors 3 from the command line" in out
    assert "tadpole run: resume: --progress off from the command line" in out
    assert "--seed" not in out


@pytest.mark.parametrize("steps", [["--steps", "500"], ["--steps=500"], []])
def test_resume_takes_steps_in_either_form_and_keeps_them_when_not_given(steps, tmp_path):
    run_dir = saved_run(tmp_path, steps=300)
    plan = resume_plan(run_dir, ["--resume", str(run_dir), *steps], cuda=False)
    assert plan.config["steps"] == (500 if steps else 300)
    assert plan.changed == (["steps"] if steps else [])


@pytest.mark.parametrize(
    ("flags", "reason"),
    [
        (["--task", "humanoid-stand"], "--task cannot change on resume"),
        (["--prompt", "a pole lying flat"], "--prompt cannot change on resume"),
        (["--video"], "--video cannot change on resume"),
        (["--actors", "0"], "--actors 0: must be at least 1"),
        (["--set", "no_such_key=1"], "TDMPCConfig fields"),
        (["--reward-norm", "minmax"], "--reward-norm cannot change on resume"),
        (["--normalization", "symexp"], "--normalization cannot change on resume"),
    ],
)
def test_resume_refuses_what_cannot_change_in_one_line_and_writes_nothing(
    flags, reason, tmp_path, capsys
):
    run_dir = saved_run(tmp_path)
    before = (run_dir / "run.json").read_text()
    assert job_run.main(["--resume", str(run_dir), *flags]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and reason in err, err
    assert (run_dir / "run.json").read_text() == before
    assert sorted(p.name for p in run_dir.iterdir()) == ["run.json"]


def children_configs(flags: list[str], tmp_path: Path) -> tuple[Any, Any]:
    """The reward server's and the learner's configs, each parsed by its own command's parser
    from the argv that `tadpole run FLAGS` gives it: JobArgv, one for the local and the Ray
    backend, over the plan as run.json holds it (what resume and a restart read)."""
    from tadpole.common.serve_config import ServeConfig
    from tadpole.config import parse
    from tadpole.job.argv import JobArgv
    from tadpole.learner.config import LearnConfig

    plan = make_plan(parse(RunConfig, flags, prog="tadpole run"), cuda=False)
    plan = Plan(**json.loads(json.dumps(dataclasses.asdict(plan))))
    argv = JobArgv(plan, tmp_path)
    server, learner = argv.server(0, 1, "-"), argv.learner(2, "-")
    serve = parse(ServeConfig, server[server.index("serve") + 1 :], prog="tadpole serve")
    at = learner.index("tadpole.learner.process") + 1
    return serve, parse(LearnConfig, learner[at:], prog="tadpole learn")


@pytest.mark.parametrize(
    ("flags", "normalization", "reward_norm"),
    [
        ([], "symlog", "none"),  # the server's and the learner's own defaults
        (["--reward-norm", "minmax"], "direct", "minmax"),  # one flag: the server asked direct
        (["--reward-norm", "standardize", "--normalization", "direct"], "direct", "standardize"),
        (["--normalization", "symexp"], "symexp", "none"),
        (["--normalization", "direct", "--video"], "direct", "none"),  # video windows too
    ],
)
def test_run_passes_the_normalisation_ablation_to_the_server_and_the_learner(
    flags, normalization, reward_norm, tmp_path
):
    serve, learn = children_configs(["--scorer", "mock", *flags], tmp_path)
    assert (serve.normalization, learn.reward_norm) == (normalization, reward_norm)
    assert serve.defaults.normalization == serve.video_defaults.normalization == normalization


@pytest.mark.parametrize(
    ("flags", "reason"),
    [
        (["--reward-norm", "minmax", "--normalization", "symlog"],
         "--reward-norm minmax rescales the direct-scaled reward: not with --normalization "
         "symlog"),
        (["--reward-norm", "bogus"], "invalid choice: 'bogus'"),
        (["--normalization", "minmax"], "invalid choice: 'minmax'"),
        (["--clip-alpha", "0.25"], "--clip-alpha is VLM-RM's, for --scorer clip"),
        (["--clip-baseline", "a cart"], "--clip-baseline is VLM-RM's, for --scorer clip"),
    ],
)  # fmt: skip
def test_a_bad_reward_flag_is_refused_in_one_line_and_leaves_no_run_folder(
    flags, reason, tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)
    try:
        code = job_run.main(["--scorer", "mock", *flags])
    except SystemExit as e:  # the parser's refusal of a value outside the choices
        code = e.code
    assert code == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and reason in err, err
    assert list(tmp_path.iterdir()) == []


def test_the_final_evaluation_takes_its_episode_count_from_the_plan(tmp_path):
    plan = make_plan(RunConfig(scorer="mock", set=["eval_episodes=3"]), cuda=False)
    backend = LocalBackend(plan, tmp_path)
    argv = backend.argv.evaluation("127.0.0.1:1", "127.0.0.1:2", "eval.r0")
    assert argv[argv.index("--episodes") + 1] == "3" and "--eval-only" in argv


# --- the learner owns "done" ----------------------------------------------------------------


def make_episode(steps: int, number: int = 0, eval: bool = False) -> Episode:
    rng = np.random.default_rng(number)
    return Episode(actor_id="a", episode=number, task="cartpole-swingup", prompt="p",
                   obs=rng.standard_normal((steps + 1, 5)).astype(np.float32),
                   action=rng.uniform(-1, 1, (steps, 1)).astype(np.float32),
                   reward=np.ones(steps, np.float32), text_reward=np.ones(steps, np.float32),
                   gt_reward=np.ones(steps, np.float32), success=np.zeros(steps, bool),
                   view_rewards=np.ones((steps, 1), np.float32), eval=eval)  # fmt: skip


def test_the_budget_cuts_at_the_steps_asked_for_and_owes_no_updates_within_seeding():
    assert budget.fit(make_episode(125), 750, 800).steps == 50  # the crossing one, cut
    assert budget.fit(make_episode(125), 800, 800) is None  # past the budget: not trained on
    assert budget.fit(make_episode(125, eval=True), 800, 800).steps == 125  # eval: never cut
    assert budget.fit(make_episode(40), 0, 800).steps == 40
    # --steps 800 within 1000 seed steps owes nothing, however many steps came in
    assert budget.promised_updates(1000, 800, 1000, 1.0) == 0
    assert budget.trained(800, 0, 800, 1000, 1.0)
    assert budget.promised_updates(900, 2000, 1000, 1.0) == 0  # still seeding
    assert budget.promised_updates(1500, 2000, 1000, 1.0) == 1500  # the catch-up, then 1/step
    assert not budget.trained(2000, 1999, 2000, 1000, 1.0)
    assert budget.trained(2000, 2000, 2000, 1000, 1.0)


def test_the_learner_says_trained_only_once_its_updates_are_done(tmp_path):
    import grpc

    from tadpole.learner.process import LearnConfig, LearnerServer
    from tadpole.protos import learner_pb2, learner_pb2_grpc

    small = ["seed_steps=40", "batch_size=16", "num_samples=32", "num_elites=4", "iterations=2",
             "train_steps=100"]  # fmt: skip
    config = LearnConfig(task="cartpole-swingup", run_dir=str(tmp_path / "run"), port=0,
                         set=small, preset="cpu-small", tensorboard=False)  # fmt: skip
    server = LearnerServer(config)
    gate = threading.Event()  # holds the training thread before its first update
    real_step = server.learner.train_step

    def held_step():
        gate.wait(600)
        return real_step()

    server.learner.train_step = held_step  # type: ignore[method-assign]
    port = server.start()
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    stub = learner_pb2_grpc.LearnerServiceStub(channel)
    try:
        for i in range(3):  # 60 + 60 + 60 env steps for a budget of 100
            assert server.learner.put_episode(make_episode(60, i)) == (False, False)
        info = stub.GetInfo(learner_pb2.LearnerInfoRequest(), timeout=30)
        assert info.env_steps == 100 and not info.trained  # steps in, updates owed
        assert server.learner.log_records == 3 and server.learner.past_budget == 1
        gate.set()
        server.learner.wake()
        done = threading.Event()
        for _ in range(6000):  # the updates run; polled, not timed
            info = stub.GetInfo(learner_pb2.LearnerInfoRequest(), timeout=30)
            if info.trained or done.wait(0.1):
                break
        assert info.trained and info.updates == 100 and info.env_steps == 100
    finally:
        gate.set()
        channel.close()
        server.stop(0)
    # a resume with a larger budget: the checkpoint's replay as it was, then 50 steps more
    bigger = LearnConfig(**{**dataclasses.asdict(config), "set": [*small, "train_steps=150"]})
    again = LearnerServer(bigger)
    try:
        lr = again.learner
        assert (lr.env_steps, lr.updates, lr.replay.num_steps) == (100, 100, 100)
        lr.put_episode(make_episode(60, 3))
        assert lr.env_steps == 150 and lr.log_records == 4
    finally:
        again.learner.close()


# --- every wait honours a signal; a start-up death is restarted ----------------------------


def hanging(path: Path) -> list[str]:
    return [sys.executable, "-c", f"open({str(path)!r}, 'w').close(); import time; time.sleep(600)"]


def local_backend(tmp_path: Path) -> LocalBackend:
    plan = make_plan(RunConfig(scorer="mock", actors=1, start_timeout_s=600), cuda=False)
    return LocalBackend(plan, tmp_path)


def test_start_up_honours_a_signal_and_leaves_no_child(tmp_path, monkeypatch):
    backend = local_backend(tmp_path)
    monkeypatch.setattr(backend.argv, "server", lambda *a: hanging(tmp_path / "s"))
    monkeypatch.setattr(backend.argv, "learner", lambda *a: hanging(tmp_path / "l"))
    stop = threading.Event()
    stop.set()  # Ctrl-C (or SIGTERM) arrived: the first wait must return
    with pytest.raises(Interrupted, match="interrupted while waiting for reward-0 to listen"):
        backend.start(stop)
    codes = backend.stop()
    assert set(codes) == {"reward-0", "learner"}
    assert all(c.exit_code() is not None for c in [*backend.servers, backend.learner])


def test_a_hung_final_evaluation_is_stopped_by_a_signal(tmp_path, monkeypatch):
    backend = local_backend(tmp_path)
    started = tmp_path / "eval-started"
    monkeypatch.setattr(backend.argv, "evaluation", lambda *a: hanging(started))
    stop = threading.Event()

    def signal_once_running():
        for _ in range(6000):
            if started.exists() or stop.wait(0.1):
                break
        stop.set()

    threading.Thread(target=signal_once_running, daemon=True).start()
    with pytest.raises(Interrupted, match="final evaluation"):
        backend.evaluate(stop)
    assert started.exists()
    assert backend.evaluator is not None and backend.evaluator.exit_code() is not None


def test_a_child_that_dies_in_start_up_is_restarted_then_reported_with_its_log(
    tmp_path, monkeypatch, capsys
):
    backend = local_backend(tmp_path)
    dying = ["sh", "-c", "echo cannot load the model; exit 3"]
    monkeypatch.setattr(backend.argv, "server", lambda *a: dying)
    monkeypatch.setattr(backend.argv, "learner", lambda *a: hanging(tmp_path / "l"))
    with pytest.raises(ChildFailed) as failed:
        backend.start(threading.Event())
    backend.stop()
    assert backend.servers[0].restarts == MAX_RESTARTS
    out = capsys.readouterr().out
    for n in range(1, MAX_RESTARTS + 1):
        assert f"reward-0 exited with code 3; restarting it ({n} of {MAX_RESTARTS})" in out
    message = str(failed.value)
    assert "reward-0 exited with code 3" in message and "cannot load the model" in message


# --- progress and the plot ------------------------------------------------------------------


def info(steps: int) -> SimpleNamespace:
    return SimpleNamespace(env_steps=steps, acted_steps=steps, seed_steps=1000, updates=0,
                           updates_target=0)  # fmt: skip


@pytest.mark.parametrize("columns", [0, 80])
def test_progress_falls_back_to_plain_lines_on_a_terminal_with_no_width(columns, tmp_path, capsys):
    master, slave = zero_column_pty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, columns, 0, 0))
    stream = os.fdopen(slave, "w")
    try:
        assert terminal_columns(stream) == columns
        progress = Progress(tmp_path, total=300, start_steps=0, stream=stream)
        progress.update(info(120))
        progress.close()
        out = capsys.readouterr().out
        if columns == 0:
            assert progress.bar is None
            assert out.startswith("tadpole run: 120/300 env steps | episodes 0 |"), out
        else:
            assert progress.bar is not None and out == ""
    finally:
        stream.close()
        os.close(master)


def test_the_plot_puts_each_evaluation_round_at_one_x_and_no_trend_on_single_episodes(
    tmp_path, monkeypatch
):
    doc = {"tdmpc": {"seed_steps": 100}, "learn": {"task": "cartpole-swingup"}, "prompt": "p"}
    (tmp_path / "learner.json").write_text(json.dumps(doc))
    (tmp_path / "metrics.csv").write_text(  # eval episodes arrive after their rounds opened
        "time,kind,actor_id,episode,env_steps,text_return,gt_return\n"
        "1,train,a,0,500,1.0,10.0\n2,eval,a,1,1375,2.0,20.0\n3,eval,a,2,2250,3.0,30.0\n"
    )
    (tmp_path / "eval.csv").write_text(
        "round,source,env_steps,updates,episodes,successes,success_rate,gt_return,text_return,"
        "time\n1,schedule,1000,900,1,0,0,20.0,2.0,2\n2,schedule,2000,1900,1,0,0,30.0,3.0,3\n"
    )
    import matplotlib.figure

    figures = []
    real = matplotlib.figure.Figure.savefig

    def keep(fig, *args, **kwargs):
        figures.append(fig)
        return real(fig, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", keep)
    assert plot(tmp_path) is not None
    (fig,) = figures
    eval_xs = []
    for ax in fig.axes:
        for line in ax.get_lines():
            xs = [float(x) for x in line.get_xdata()]
            if line.get_linestyle() not in ("None", "", " ") and len(xs) == 2 and 500 not in xs:
                if xs != [100.0, 100.0]:  # the seeding line is vertical at x = seed_steps
                    raise AssertionError(f"a trend line between single-episode rounds: {xs}")
            if line.get_marker() in ("s", "D"):
                eval_xs.append(xs)
    assert eval_xs == [[1000.0, 2000.0]] * 3  # one x per round, in every panel
    rows = [{"env_steps": "1000", "gt_return": "1", "episodes": "1"}]
    assert eval_points([], rows, "gt_return") == ([1000], [1.0])
    assert trend_segments([1, 2, 3], [1.0, 2.0, 3.0], [1, 3, 3]) == [((2, 3), (2.0, 3.0))]


# --- the layout -------------------------------------------------------------------------------


def test_the_learner_imports_nothing_of_the_job_and_the_job_has_no_import_cycle():
    code = (
        "import sys, tadpole.learner.process\n"
        "print(sorted(m for m in sys.modules if m.startswith('tadpole.job')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300)  # fmt: skip
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stdout + out.stderr
    import ast

    job = Path(__file__).resolve().parent.parent / "tadpole" / "job"
    graph: dict[str, set[str]] = {}
    for path in job.glob("*.py"):
        name = f"tadpole.job.{path.stem}"
        graph[name] = set()
        tree = ast.parse(path.read_text())
        typing_only = {  # `if TYPE_CHECKING:` imports are for the type checker, not a cycle
            id(n)
            for block in ast.walk(tree)
            if isinstance(block, ast.If) and getattr(block.test, "id", "") == "TYPE_CHECKING"
            for n in ast.walk(block)
        }
        for node in ast.walk(tree):
            if id(node) in typing_only:
                continue
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
                graph[name] |= {n for n in names if n.startswith("tadpole.job.")}
    graph = {
        k: {v for v in vs if v in graph and v != "tadpole.job.__init__"} for k, vs in graph.items()
    }

    def reaches(start: str, goal: str, seen: set[str]) -> bool:
        return any(n == goal or (n not in seen and reaches(n, goal, seen | {n}))
                   for n in graph[start])  # fmt: skip

    cycles = [m for m in graph if reaches(m, m, set())]
    assert cycles == [], cycles
