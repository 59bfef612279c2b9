"""`tadpole run --ray` on a real two-node Ray cluster started on this machine.

The head node stands in for a GPU node (custom resource `gpu_node`), the second node for a CPU
node (`cpu_node`); both advertise 127.0.0.2 so all traffic stays on loopback. The job uses
the mock scorer (it stands in for the diffusion model); everything else is real: Ray's
placement and restarts, gRPC between the processes, MuJoCo, TD-MPC and the episode log.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import signal
import socket
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import pytest

from tadpole.learner.episode_log import EpisodeLog

pytestmark = pytest.mark.slow

RAY = str(Path(sys.executable).with_name("ray"))
NODE_IP = "127.0.0.2"
"""A loopback address that Ray does not rewrite to the host's interface address (it does so for
127.0.0.1 and localhost), so that every connection stays on loopback."""
ENV = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
ENV.setdefault("MUJOCO_GL", "egl")
# Ray >= 2.61 turns token authentication on by default: every node, the driver and this test
# share one token (older Ray ignores these)
ENV |= {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(16)}


def free_port() -> int:
    with socket.socket() as s:
        s.bind((NODE_IP, 0))
        return int(s.getsockname()[1])


def ray_start(cpus: int, *args: str) -> None:
    common = ["--node-ip-address", NODE_IP, "--num-cpus", str(cpus),
              "--object-store-memory", str(80 * 2**20), "--disable-usage-stats"]  # fmt: skip
    out = subprocess.run([RAY, "start", *args, *common], env=ENV, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


@pytest.fixture(scope="module")
def cluster():
    port = free_port()
    address = f"{NODE_IP}:{port}"
    try:
        ray_start(2, "--head", "--port", str(port), "--resources", '{"gpu_node": 2}',
                  "--include-dashboard=false")  # fmt: skip
        ray_start(3, "--address", address, "--resources", '{"cpu_node": 3}')  # 3 actors
        yield address
    finally:
        subprocess.run([RAY, "stop", "--force"], env=ENV, capture_output=True)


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


def node_kinds(address: str) -> dict[str, str]:
    """Node id -> "gpu" or "cpu" (its stand-in resource), asked from a driver of its own."""
    probe = (
        "import json, sys, ray\n"
        "ray.init(address=sys.argv[1], log_to_driver=False)\n"
        "print(json.dumps({n['NodeID']: 'gpu' if 'gpu_node' in n['Resources'] else 'cpu'"
        " for n in ray.nodes() if n['Alive']}))\n"
    )
    out = subprocess.run([sys.executable, "-c", probe, address], env=ENV, capture_output=True,
                         text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def placement(run_dir: Path) -> dict:
    try:
        return json.loads((run_dir / "placement.json").read_text())
    except (OSError, ValueError):
        return {}


def episodes(run_dir: Path) -> list:
    path = run_dir / "episodes.log"
    return list(EpisodeLog(path)) if path.exists() else []


@pytest.mark.timeout(1500)
def test_job_on_two_nodes_places_roles_scales_restarts_and_loses_nothing(cluster, tmp_path):
    run_dir, log = tmp_path / "run", tmp_path / "run.log"
    argv = [sys.executable, "-m", "tadpole", "run", "--ray", cluster, "--scorer", "mock",
            "--task", "cartpole-swingup", "--steps", "480", "--actors", "2",
            "--episode-steps", "40", "--checkpoint-every", "80", "--run-dir", str(run_dir),
            "--no-progress",
            "--resources", "reward:CPU=0.5,gpu_node=1", "learner:CPU=1,gpu_node=1",
            "actor:CPU=1,cpu_node=1",
            "--set", "seed_steps=80", "batch_size=32", "num_samples=64", "num_elites=8",
            "iterations=2", "updates_per_step=0.25"]  # fmt: skip
    with open(log, "w") as out:
        proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, env=ENV)
    try:
        roles = {"reward-0", "learner", "actor-0", "actor-1"}
        where = wait_for("every process to start", lambda: roles <= set(placement(run_dir))
                         and placement(run_dir), proc, log)  # fmt: skip

        kind = node_kinds(cluster)
        assert sorted(set(kind.values())) == ["cpu", "gpu"], kind
        placed = {name: kind[w["node_id"]] for name, w in where.items()}
        assert placed == {"reward-0": "gpu", "learner": "gpu", "actor-0": "cpu",
                          "actor-1": "cpu"}, placed  # fmt: skip

        # more actors while it runs: `tadpole scale RUN --actors 3`, placed on the CPU node
        scale = [sys.executable, "-m", "tadpole", "scale", str(run_dir), "--actors", "3"]
        assert subprocess.run(scale, env=ENV, capture_output=True).returncode == 0
        added = wait_for("a third actor", lambda: placement(run_dir).get("actor-2"), proc, log)
        assert kind[added["node_id"]] == "cpu", added

        wait_for("two episodes", lambda: len(episodes(run_dir)) >= 2, proc, log)
        for name in ("actor-0", "reward-0"):  # kill the Ray worker process of each
            os.kill(placement(run_dir)[name]["worker_pid"], signal.SIGKILL)
            wait_for(f"{name} restarted by Ray",
                     lambda n=name: placement(run_dir).get(n, {}).get("start", 0) >= 1, proc,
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
    assert {"actor-0", "actor-0~1", "actor-1"} <= set(by_actor), dict(by_actor)
    # every incarnation that stopped cleanly delivered exactly what the log holds from it
    for name in ("actor-0", "actor-1", "actor-2"):
        text = (run_dir / "logs" / f"{name}.log").read_text()
        said = [int(n) for n in re.findall(r"tadpole actor: stopped: .*?(\d+) delivered", text)]
        assert said, text[-2000:]
        clean = "actor-0~1" if name == "actor-0" else name
        assert said[-1] == len(by_actor.get(clean, [])), (name, said, dict(by_actor))
    assert (run_dir / "checkpoint").exists() and (run_dir / "plot.png").exists()
