"""`tadpole run --ray` on a real two-node Ray cluster started on this machine.

Placement and restarts (a reward server's, actors' and the Registry's workers SIGKILLed),
`tadpole scale`, an unsatisfiable request refused up front, the non-head node's raylet
SIGKILLed (the run ends in one line and `--resume` completes it; or it waits and a signal
stops it), `ray job submit` with `tadpole run --ray auto`, and the bench and this fixture
leaving a user's own Ray alone.

The head node stands in for a GPU node (custom resource `gpu_node`), the second node for a CPU
node (`cpu_node`); both advertise 127.0.0.2 so all traffic stays on loopback. The cluster is
the test's own (tadpole.benchmarks.local_ray: own temp dir, ports and token), and the test
stops only it: a Ray cluster of the user's on this machine keeps running. The job uses
the mock scorer (it stands in for the diffusion model); everything else is real: Ray's
placement and restarts, gRPC between the processes, MuJoCo, TD-MPC and the episode log.
"""

from __future__ import annotations

import functools
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import pytest

from tadpole.benchmarks.local_ray import NODE_IP, RAY, LocalRay, free_ports
from tadpole.learner.episode_log import EpisodeLog

pytestmark = pytest.mark.slow

ENV = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
ENV["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{ENV.get('PATH', '')}"  # `tadpole`


@pytest.fixture(scope="module")
def ray_cluster():
    """Two nodes of a Ray cluster of the test's own (temp dir, ports, token; see LocalRay)."""
    with LocalRay(base_env=ENV) as local:
        local.start_node(2, {"gpu_node": 2}, head=True)
        local.start_node(3, {"cpu_node": 3})  # 3 actors
        yield local


def wait_for(what: str, predicate, proc: subprocess.Popen, log: Path, timeout_s: float = 420.0):
    """Poll `predicate` until it returns a truthy value; fail at once if the run exits."""
    until = time.monotonic() + timeout_s
    while time.monotonic() < until:
        value = predicate()
        if value:
            return value
        if proc.poll() is not None:
            pytest.fail(f"the run exited ({proc.returncode}) before {what}:\n{log.read_text()}")
        time.sleep(0.2)
    pytest.fail(f"timed out waiting for {what}:\n{log.read_text()[-3000:]}")


def node_kinds(cluster: LocalRay) -> dict[str, str]:
    """Node id -> "gpu" or "cpu" (its stand-in resource), asked from a driver of its own."""
    probe = (
        "import json, sys, ray\n"
        "ray.init(address=sys.argv[1], log_to_driver=False)\n"
        "print(json.dumps({n['NodeID']: 'gpu' if 'gpu_node' in n['Resources'] else 'cpu'"
        " for n in ray.nodes() if n['Alive']}))\n"
    )
    out = subprocess.run([sys.executable, "-c", probe, cluster.address], env=cluster.env,
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def placement(run_dir: Path) -> dict:
    try:
        return json.loads((run_dir / "placement.json").read_text())
    except (OSError, ValueError):
        return {}


def episodes(run_dir: Path) -> list:
    path = run_dir / "episodes.log"
    return list(EpisodeLog(path)) if path.exists() else []


def job_argv(address: str, run_dir: Path, *extra: str, steps: int = 480) -> list[str]:
    """A short mock-scorer job on the two-node cluster: servers on the GPU stand-in node,
    actors on the CPU stand-in node."""
    return [sys.executable, "-m", "tadpole", "run", "--ray", address, "--scorer", "mock",
            "--task", "cartpole-swingup", "--steps", str(steps), "--actors", "2",
            "--episode-steps", "40", "--run-dir", str(run_dir), "--no-progress",
            "--resources", "reward:CPU=0.5,gpu_node=1", "learner:CPU=1,gpu_node=1",
            "actor:CPU=1,cpu_node=1",
            "--set", "seed_steps=80", "batch_size=32", "num_samples=64", "num_elites=8",
            "iterations=2", "updates_per_step=0.25", *extra]  # fmt: skip


@pytest.mark.timeout(1500)
def test_job_on_two_nodes_places_roles_scales_restarts_and_loses_nothing(ray_cluster, tmp_path):
    run_dir, log = tmp_path / "run", tmp_path / "run.log"
    # Steps enough that the job outlasts its four kills and restarts on a loaded box (at load 6,
    # 1600 ran out while the last actor killed was already being stopped: nothing to restart).
    argv = job_argv(ray_cluster.address, run_dir, "--checkpoint-every", "80", steps=3200)
    with open(log, "w") as out:
        proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, env=ray_cluster.env)
    try:
        roles = {"reward-0", "learner", "actor-0", "actor-1"}
        where = wait_for("every process to start", lambda: roles <= set(placement(run_dir))
                         and placement(run_dir), proc, log)  # fmt: skip

        kind = node_kinds(ray_cluster)
        assert sorted(set(kind.values())) == ["cpu", "gpu"], kind
        placed = {name: kind[w["node_id"]] for name, w in where.items()}
        assert placed == {"reward-0": "gpu", "learner": "gpu", "actor-0": "cpu",
                          "actor-1": "cpu"}, placed  # fmt: skip

        # more actors while it runs: `tadpole scale RUN --actors 3`, placed on the CPU node
        scale = [sys.executable, "-m", "tadpole", "scale", str(run_dir), "--actors", "3"]
        assert subprocess.run(scale, env=ray_cluster.env, capture_output=True).returncode == 0
        added = wait_for("a third actor", lambda: placement(run_dir).get("actor-2"), proc, log)
        assert kind[added["node_id"]] == "cpu", added

        # each actor killed below has delivered an episode before (so its first id is in the log)
        wait_for("an episode from actor-0 and from actor-1",
                 lambda: {"actor-0", "actor-1"} <= {ep.actor_id for ep in episodes(run_dir)},
                 proc, log)  # fmt: skip
        for name in ("actor-0", "reward-0"):  # kill the Ray worker process of each
            os.kill(placement(run_dir)[name]["worker_pid"], signal.SIGKILL)
            wait_for(f"{name} restarted by Ray",
                     lambda n=name: placement(run_dir).get(n, {}).get("start", 0) >= 1, proc,
                     log)  # fmt: skip
        # the Registry dies too (its worker, SIGKILL): Ray restarts it on the driver's node,
        # from its state in the run folder, so actor-1's restart still gets a new id
        (registry,) = [
            pid for pid in ray_cluster.pids() if cmdline(pid).startswith("ray::Registry")
        ]
        os.kill(registry, signal.SIGKILL)
        os.kill(placement(run_dir)["actor-1"]["worker_pid"], signal.SIGKILL)
        wait_for("actor-1 restarted by Ray",
                 lambda: placement(run_dir).get("actor-1", {}).get("start", 0) >= 1, proc,
                 log)  # fmt: skip
        code = proc.wait(timeout=900)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=120)
    output = log.read_text()
    assert code == 0, output

    by_actor: dict[str, list[int]] = defaultdict(list)
    for ep in episodes(run_dir):
        by_actor[ep.actor_id].append(ep.episode)
    for actor, numbers in by_actor.items():  # no gaps, no repeats: nothing lost or doubled
        assert sorted(numbers) == list(range(len(numbers))), (actor, numbers)
    assert {"actor-0", "actor-0~1", "actor-1", "actor-1~1"} <= set(by_actor), dict(by_actor)
    # every incarnation that stopped cleanly delivered exactly what the log holds from it
    for name in ("actor-0", "actor-1", "actor-2"):
        text = (run_dir / "logs" / f"{name}.log").read_text()
        said = [int(n) for n in re.findall(r"tadpole actor: stopped: .*?(\d+) delivered", text)]
        assert said, text[-2000:]
        clean = {"actor-0": "actor-0~1", "actor-1": "actor-1~1"}.get(name, name)
        assert said[-1] == len(by_actor.get(clean, [])), (name, said, dict(by_actor))
    assert (run_dir / "checkpoint").exists() and (run_dir / "plot.png").exists()


# --- placement up front, lost nodes, signals -------------------------------------------------


@pytest.mark.timeout(600)
def test_an_unsatisfiable_request_fails_at_once_naming_the_resource(ray_cluster, tmp_path):
    run_dir = tmp_path / "run"
    # two replicas at gpu_node=1.5 and a learner at 0.5 on a cluster that has gpu_node=2
    argv = job_argv(ray_cluster.address, run_dir, "--reward-replicas", "2", "--resources",
                    "reward:CPU=0.5,gpu_node=1.5", "learner:CPU=1,gpu_node=0.5")  # fmt: skip
    start = time.monotonic()
    out = subprocess.run(argv, env=ray_cluster.env, capture_output=True, text=True, timeout=300)
    took = time.monotonic() - start  # Python's start and joining the cluster included
    assert out.returncode == 1, out.stdout + out.stderr
    said = [ln for ln in out.stderr.splitlines() if ln.startswith("tadpole run: ")]
    assert said == [
        "tadpole run: the Ray cluster cannot hold this job: the job asks for gpu_node=3.5 in "
        "all (reward 2 x 1.5, learner 0.5); the cluster has gpu_node=2"
    ], out.stderr
    assert "Traceback" not in out.stderr and not (run_dir / "placement.json").exists()
    print(f"refused in {took:.1f} s")
    assert took < 60, f"{took:.0f} s to refuse"


def lost_node_run(local: LocalRay, run_dir: Path, log: Path, mode: str):
    """Start the job, let two episodes in, SIGKILL the CPU node's raylet: (proc, node)."""
    local.start_node(2, {"gpu_node": 2}, head=True)
    node = local.start_node(2, {"cpu_node": 2})
    argv = job_argv(local.address, run_dir, "--on-node-loss", mode, steps=2000)  # outlasts the loss
    with open(log, "w") as out:
        proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, env=local.env)
    wait_for("two episodes", lambda: len(episodes(run_dir)) >= 2, proc, log)
    os.kill(local.raylet_pid(node), signal.SIGKILL)
    return proc


def check_episodes(run_dir: Path) -> dict[str, list[int]]:
    """Every actor id's episodes once each, numbered without a gap: none lost or doubled."""
    by_actor: dict[str, list[int]] = defaultdict(list)
    for ep in episodes(run_dir):
        by_actor[ep.actor_id].append(ep.episode)
    for actor, numbers in by_actor.items():
        assert sorted(numbers) == list(range(len(numbers))), (actor, numbers)
    return by_actor


@pytest.mark.timeout(2400)
def test_a_lost_node_ends_the_run_in_one_line_and_resume_completes_it(tmp_path):
    run_dir, log = tmp_path / "run", tmp_path / "run.log"
    with LocalRay(base_env=ENV) as local:
        proc = lost_node_run(local, run_dir, log, "stop")
        try:
            code = proc.wait(timeout=600)
        finally:
            if proc.poll() is None:
                proc.kill()
        output = log.read_text()
        assert code == 1, output
        said = [ln for ln in output.splitlines() if "--on-node-loss stop" in ln]
        assert len(said) == 1, output
        assert " is gone: " in said[0] and "cpu_node" in said[0], said
        assert said[0].endswith(f"continue with `tadpole run --resume {run_dir}`"), said
        before = check_episodes(run_dir)
        assert before, "no episode arrived before the node was lost"

        local.start_node(2, {"cpu_node": 2})  # a replacement node joins
        resume = [sys.executable, "-m", "tadpole", "run", "--resume", str(run_dir), "--progress"]
        out = subprocess.run(resume, env=local.env, capture_output=True, text=True, timeout=1200)
        assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-4000:]
        assert "on Ray" in out.stdout, out.stdout  # --ray came from run.json, not the command
    after = check_episodes(run_dir)
    for actor, numbers in before.items():  # what the first part delivered is all still there
        assert after[actor][: len(numbers)] == numbers, actor
    plan = json.loads((run_dir / "run.json").read_text())
    final = [ep for ep in episodes(run_dir) if ep.actor_id == f"eval.r{plan['incarnation']}"]
    assert len(final) == plan["eval_episodes"] and all(ep.eval for ep in final), final
    assert not (run_dir / "scale.json").exists() and not (run_dir / "ray-registry.json").exists()
    counts = re.findall(r"(\d+)/(\d+) env steps", out.stdout)  # the plain progress lines
    assert counts and all(int(n) <= int(total) for n, total in counts), counts


@pytest.mark.timeout(1800)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "Ctrl-C"])
def test_a_signal_stops_a_job_whose_lost_actors_wait_for_a_node(tmp_path, sig):
    run_dir, log = tmp_path / "run", tmp_path / "run.log"
    with LocalRay(base_env=ENV) as local:
        proc = lost_node_run(local, run_dir, log, "wait")
        try:
            wait_for("the line on what the lost actors wait for",
                     lambda: "wait for resources" in log.read_text(), proc, log)  # fmt: skip
            start = time.monotonic()
            proc.send_signal(sig)
            code = proc.wait(timeout=120)
            took = time.monotonic() - start
        finally:
            if proc.poll() is None:
                proc.kill()
    output = log.read_text()
    assert code == 130, output
    said = [ln for ln in output.splitlines() if "wait for resources" in ln]
    assert len(said) == 1, said
    assert " is gone: actor-0, actor-1 wait for resources: they ask for " in said[0], said
    assert "cpu_node=0: no node offers cpu_node" in said[0], said
    check_episodes(run_dir)
    print(f"{sig.name} to exit: {took:.1f} s")
    assert took < 30, f"{took:.0f} s from {sig.name} to exit"


@pytest.mark.timeout(1800)
def test_ray_job_submit_runs_the_job_with_ray_auto(tmp_path):
    """The way Ray users launch work: `ray job submit -- tadpole run --ray auto ...`; the
    driver runs under Ray's job server on the head, as the KubeRay RayJob runs it. The
    evaluation's videos and every process's log are in the run folder."""
    run_dir = tmp_path / "run"
    with LocalRay(base_env=ENV) as local:
        local.start_node(2, {"gpu_node": 2}, head=True, dashboard=True)
        local.start_node(3, {"cpu_node": 3})
        entrypoint = ["tadpole", *job_argv("auto", run_dir)[3:]]  # tadpole run --ray auto ...
        assert entrypoint[:4] == ["tadpole", "run", "--ray", "auto"]
        submit = [RAY, "job", "submit", "--address", local.dashboard_url, "--submission-id",
                  "tadpole-test", "--", *entrypoint]  # fmt: skip
        out = subprocess.run(submit, env=local.env, capture_output=True, text=True, timeout=1500)
        output = out.stdout + out.stderr
        assert out.returncode == 0 and "succeeded" in output, output[-4000:]
    assert "tadpole run: on Ray" in output, output[-4000:]  # the driver's output, through Ray
    check_episodes(run_dir)
    plan = json.loads((run_dir / "run.json").read_text())
    final = [ep for ep in episodes(run_dir) if ep.actor_id == f"eval.r{plan['incarnation']}"]
    assert len(final) == plan["eval_episodes"], final
    assert (run_dir / "checkpoint").exists() and (run_dir / "plot.png").exists()
    # the final evaluation's video lands in the run folder, as does each process's log
    videos = list((run_dir / "videos").glob(f"eval.r{plan['incarnation']}-episode*.mp4"))
    assert videos and all(v.stat().st_size > 1000 for v in videos), sorted(run_dir.rglob("*"))
    logs = {p.stem for p in (run_dir / "logs").glob("*.log")}
    assert {"reward-0", "learner", "actor-0", "actor-1", final[0].actor_id} <= logs, logs


# --- isolation: the bench and this fixture leave a user's own Ray alone ------------------------


def pid_alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.fixture
def users_ray():
    """An unrelated Ray cluster, started the way a user starts one (`ray start --head`)."""
    other = LocalRay(base_env=ENV)  # for a temp dir, a token and its clean-up by marker only
    gcs, client, dashboard, agent = free_ports(4)
    argv = [RAY, "start", "--head", "--node-ip-address", NODE_IP, "--port", str(gcs),
            "--temp-dir", other.temp_dir, "--num-cpus", "1", "--object-store-memory",
            str(80 * 2**20), "--ray-client-server-port", str(client), "--dashboard-port",
            str(dashboard), "--dashboard-agent-listen-port", str(agent),
            "--include-dashboard=false", "--disable-usage-stats"]  # fmt: skip
    out = subprocess.run(argv, env=other.env, capture_output=True, text=True, timeout=300)
    try:
        assert out.returncode == 0, out.stdout + out.stderr
        other.address = f"{NODE_IP}:{gcs}"
        yield other
    finally:
        other.stop()  # its processes, found by their marker: nothing else


def healthy(cluster: LocalRay) -> bool:
    check = [RAY, "health-check", "--address", cluster.address]
    return subprocess.run(check, env=cluster.env, capture_output=True, timeout=120).returncode == 0


@pytest.mark.timeout(1200)
def test_bench_and_fixture_stop_only_their_own_ray(users_ray):
    theirs = users_ray.pids()
    assert theirs and healthy(users_ray)
    with LocalRay(base_env=ENV) as mine:  # what the fixture above does, on a smaller scale
        mine.start_node(1, head=True)
        mine.start_node(1, {"cpu_node": 1})
        ours = mine.pids()
        assert ours and not set(ours) & set(theirs)
    assert not [p for p in ours if pid_alive(p)], "a process of the stopped cluster lives on"
    bench = [sys.executable, "-m", "tadpole", "bench", "ray", "--rounds", "1", "--steps", "240",
             "--actors", "1", "--idle-s", "1"]  # fmt: skip
    out = subprocess.run(bench, env=ENV, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stdout + out.stderr[-3000:]
    assert "Ray / local env steps/s: median" in out.stdout, out.stdout
    assert "Ray's own daemons:" in out.stdout, out.stdout
    assert all(pid_alive(p) for p in theirs), "the bench or the fixture stopped the user's Ray"
    assert healthy(users_ray)


def test_bench_says_why_ray_did_not_start(monkeypatch, capsys):
    from tadpole.benchmarks import local_ray, ray_overhead

    tiny = functools.partial(local_ray.LocalRay, object_store_bytes=1000)  # below Ray's minimum
    monkeypatch.setattr(ray_overhead, "LocalRay", tiny)
    assert ray_overhead.main(["--rounds", "1", "--steps", "40", "--idle-s", "0"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("tadpole bench ray: Ray did not start: "), err
    assert "object store memory" in err[0] and "minimum" in err[0], err


def test_a_restarted_server_waits_for_its_predecessors_port_and_then_takes_it():
    """A Process restarted on the same node reuses its predecessor's port (its clients keep the
    address), and the predecessor holds it while it drains after its SIGTERM: the restart must
    wait for the port, not fail its start on it (that cost reward-0 all its restarts once)."""
    import socket
    import threading

    from tadpole.job.ray_actors import wait_free

    held = socket.socket()
    held.bind((NODE_IP, 0))
    held.listen()
    port = held.getsockname()[1]
    try:
        assert wait_free(NODE_IP, port, 0.2) is False  # the predecessor still listens
        freed: list[bool] = []
        waiter = threading.Thread(target=lambda: freed.append(wait_free(NODE_IP, port, 120)))
        waiter.start()
        held.close()
        waiter.join(120)
        assert freed == [True]
    finally:
        held.close()
