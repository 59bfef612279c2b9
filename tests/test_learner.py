"""The learner process over real gRPC: durable acks, duplicates, batched Act, resume, bad input."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import grpc
import numpy as np
import pytest
import torch

from tadpole.episodes import Episode, encode_episode
from tadpole.learner.episode_log import EpisodeLog
from tadpole.learner.process import LearnConfig, LearnerServer, apply_overrides
from tadpole.protos import learner_pb2, learner_pb2_grpc

TASK = "cartpole-swingup"  # 5-d states, 1-d actions
SMALL = ["seed_steps=40", "batch_size=16", "num_samples=32", "num_elites=4", "iterations=2"]


def episode(actor: str, number: int, steps: int = 20, *, eval: bool = False) -> Episode:
    rng = np.random.default_rng(hash((actor, number)) % 2**32)
    return Episode(
        actor_id=actor,
        episode=number,
        task=TASK,
        prompt="a pole pointing up",
        obs=rng.standard_normal((steps + 1, 5)).astype(np.float32),
        action=rng.uniform(-1, 1, (steps, 1)).astype(np.float32),
        reward=rng.random(steps).astype(np.float32),
        text_reward=rng.random(steps).astype(np.float32),
        gt_reward=rng.random(steps).astype(np.float32),
        success=np.zeros(steps, bool),
        view_rewards=rng.random((steps, 1)).astype(np.float32),
        eval=eval,
    )


def put(stub, ep: Episode) -> learner_pb2.EpisodeAck:
    return stub.PutEpisode(
        learner_pb2.Episode(actor_id=ep.actor_id, episode=ep.episode, payload=encode_episode(ep)),
        timeout=30,
    )


def act(stub, states: np.ndarray, actor: str = "a", **kw) -> learner_pb2.ActResponse:
    n = states.shape[0]
    return stub.Act(
        learner_pb2.ActRequest(
            actor_id=actor,
            states=states.astype("<f4").tobytes(),
            shape=list(states.shape),
            env_ids=list(range(n)),
            first=[True] * n,
            explore=True,
            **kw,
        ),
        timeout=60,
    )


@pytest.fixture
def learner(tmp_path):
    servers = []

    def start(**overrides):
        values = {"task": TASK, "run_dir": str(tmp_path / "run"), "port": 0, "set": SMALL,
                  "preset": "cpu-small", "tensorboard": False,
                  "checkpoint_every": 10**9}  # fmt: skip
        config = LearnConfig(**{**values, **overrides})
        server = LearnerServer(config)
        port = server.start()
        channel = grpc.insecure_channel(f"127.0.0.1:{port}")
        servers.append((server, channel))
        return server, learner_pb2_grpc.LearnerServiceStub(channel)

    yield start
    for server, channel in servers:
        channel.close()
        if not server._stop.is_set():
            server.stop(0)


def test_an_ack_means_the_episode_is_on_disk_and_resends_are_dropped(learner, tmp_path):
    server, stub = learner(train=False)
    ack = put(stub, episode("a", 0))
    assert (ack.duplicate, ack.env_steps) == (False, 20)
    stored = list(EpisodeLog(tmp_path / "run" / "episodes.log"))  # a second reader, from disk
    assert [(e.actor_id, e.episode) for e in stored] == [("a", 0)]
    again = put(stub, episode("a", 0))
    assert (again.duplicate, again.env_steps) == (True, 20)
    assert put(stub, episode("b", 0)).env_steps == 40
    info = stub.GetInfo(learner_pb2.LearnerInfoRequest(), timeout=5)
    assert (info.obs_dim, info.action_dim, info.env_steps, info.seed_steps) == (5, 1, 40, 40)


def test_bad_episodes_and_bad_states_get_invalid_argument_and_harm_nothing(learner):
    server, stub = learner(train=False)
    for payload, match in ((b"\x93junk", "bad episode"), (b"", "bad episode")):
        with pytest.raises(grpc.RpcError) as e:
            stub.PutEpisode(
                learner_pb2.Episode(actor_id="a", episode=0, payload=payload), timeout=5
            )
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and match in e.value.details()
    wrong = episode("a", 0)
    mismatched = learner_pb2.Episode(actor_id="a", episode=1, payload=encode_episode(wrong))
    with pytest.raises(grpc.RpcError, match="payload names"):
        stub.PutEpisode(mismatched, timeout=5)
    with pytest.raises(grpc.RpcError) as e:
        act(stub, np.zeros((2, 4), np.float32))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "(N, 5)" in e.value.details()
    with pytest.raises(grpc.RpcError, match="NaN"):
        act(stub, np.full((1, 5), np.nan, np.float32))
    assert not put(stub, episode("a", 0)).duplicate  # nothing was stored by the failures
    assert act(stub, np.zeros((3, 5), np.float32)).shape == [3, 1]


def test_act_is_random_while_seeding_then_plans_and_batches_actors(learner):
    server, stub = learner(train=False)
    states = np.random.default_rng(0).standard_normal((4, 5)).astype(np.float32)
    seeding = act(stub, states)
    actions = np.frombuffer(seeding.actions, "<f4").reshape(seeding.shape)
    assert seeding.random and actions.shape == (4, 1) and np.abs(actions).max() <= 1
    put(stub, episode("a", 0, steps=40))  # seed_steps reached
    planned = act(stub, states)
    assert not planned.random and list(planned.shape) == [4, 1]
    assert np.abs(np.frombuffer(planned.actions, "<f4")).max() <= 1
    before = server.servicer.batcher.stats.batches
    results: list[learner_pb2.ActResponse] = []

    def one(i: int) -> None:
        results.append(act(stub, states[i : i + 1], actor=f"actor-{i}"))

    threads = [threading.Thread(target=one, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 4 and all(not r.random for r in results)
    assert server.servicer.batcher.stats.batches - before < 4  # some requests shared a call


def test_training_runs_once_seeded_and_a_restart_resumes_from_checkpoint_and_log(learner):
    server, stub = learner(set=SMALL + ["updates_per_step=0.5"])
    for i in range(3):
        put(stub, episode("a", i))
    deadline = time.monotonic() + 120
    while server.learner.updates < 30 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert server.learner.updates == 30  # 0.5 updates per env step, 60 steps in
    server.stop()  # final checkpoint
    again, stub = learner(set=SMALL + ["updates_per_step=0.5"])
    lr = again.learner
    assert (lr.env_steps, lr.log_records, lr.updates) == (60, 3, 30)
    assert lr.replay.num_steps == 60
    assert put(stub, episode("a", 2)).duplicate  # dedup survives the restart
    assert not put(stub, episode("a", 3)).duplicate


def test_overrides_are_typed_and_checked():
    from tadpole.learner.config import PRESETS

    cfg = apply_overrides(PRESETS["default"], ["seed_steps=10", "lr=3e-4"])
    assert (cfg.seed_steps, cfg.lr) == (10, 3e-4)
    with pytest.raises(ValueError, match="KEY=VALUE"):
        apply_overrides(cfg, ["nonsense=1"])
    with pytest.raises(ValueError, match="is a int"):
        apply_overrides(cfg, ["seed_steps=ten"])


def test_a_sigkilled_learner_loses_no_acknowledged_episode(tmp_path):
    run_dir, port_file = tmp_path / "run", tmp_path / "port"
    argv = [sys.executable, "-m", "tadpole.learner.process", "--task", TASK, "--run-dir",
            str(run_dir), "--port", "0", "--port-file", str(port_file), "--preset", "cpu-small",
            "--no-tensorboard", "--set", *SMALL]  # fmt: skip

    def start() -> tuple[subprocess.Popen, learner_pb2_grpc.LearnerServiceStub]:
        port_file.unlink(missing_ok=True)
        proc = subprocess.Popen(
            argv, env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        )
        until = time.monotonic() + 60
        while not port_file.exists():
            assert proc.poll() is None and time.monotonic() < until, "learner did not start"
            time.sleep(0.05)
        channel = grpc.insecure_channel(f"127.0.0.1:{int(port_file.read_text())}")
        return proc, learner_pb2_grpc.LearnerServiceStub(channel)

    proc, stub = start()
    acked = [put(stub, episode("a", i)).episode for i in range(5)]
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    proc, stub = start()
    try:
        info = stub.GetInfo(learner_pb2.LearnerInfoRequest(), timeout=10)
        assert info.env_steps == 100 and acked == [0, 1, 2, 3, 4]
        assert all(put(stub, episode("a", i)).duplicate for i in range(5))
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0
        assert (run_dir / "checkpoint" / "learner.json").exists()
    finally:
        if proc.poll() is None:
            proc.kill()


def test_weights_are_published_as_safetensors_for_actors_that_plan_locally(learner):
    from safetensors.torch import load

    from tadpole.learner.tdmpc import TDMPC

    server, stub = learner(train=False)
    weights = stub.GetWeights(learner_pb2.GetWeightsRequest(have_version=0), timeout=10)
    assert weights.version >= 1 and weights.safetensors
    local = TDMPC(server.learner.cfg, 5, 1, device="cpu", seed=1)
    local.load_policy_state_dict(load(weights.safetensors))  # an actor's own planner
    state = local.policy_state_dict()
    published = server.learner.agent.policy_state_dict()
    assert all(torch.equal(state[k], published[k].cpu()) for k in published)
    current = stub.GetWeights(
        learner_pb2.GetWeightsRequest(have_version=weights.version), timeout=10
    )
    assert current.version == weights.version and not current.safetensors  # nothing to resend
