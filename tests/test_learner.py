"""The learner process over real gRPC: durable acks, duplicates, batched Act, resume, bad input."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time

import grpc
import numpy as np
import pytest

from tadpole.common.episodes import Episode, encode_episode
from tadpole.config import apply_overrides
from tadpole.learner.episode_log import EpisodeLog
from tadpole.learner.process import LearnConfig, LearnerServer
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
    stored = list(EpisodeLog(tmp_path / "run" / "episodes.log", readonly=True))  # from disk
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


@pytest.mark.parametrize("norm", ["minmax", "standardize"])
def test_reward_norm_rescales_text_rewards_with_run_statistics_saved_with_checkpoints(
    learner, norm
):
    """The replay trains on f(text reward) + bonus, f the empirical normalisation over the run's
    statistics so far (the formula, written out); a restart restores them from the checkpoint."""
    server, stub = learner(train=False, reward_norm=norm)
    eps = [episode("a", i) for i in range(3)]
    eps[1].success[-3:] = True  # a success bonus, kept as it is
    eps[1].reward[-3:] += 2.0
    seen: list[np.ndarray] = []
    stored = []
    for ep in eps:
        put(stub, ep)
        seen.append(ep.text_reward.astype(np.float64))
        every = np.concatenate(seen)
        if norm == "minmax":
            lo, hi = every.min(), every.max()
            expected = 2 * (ep.text_reward - lo) / (hi - lo) - 1
        else:
            expected = (ep.text_reward - every.mean()) / every.std()
        stored.append(expected + (ep.reward - ep.text_reward))
    rewards = server.learner.replay._reward[: server.learner.replay.num_steps].cpu().numpy()
    np.testing.assert_allclose(rewards, np.concatenate(stored), rtol=1e-5, atol=1e-5)
    stats = server.learner.reward_stats.state()
    server.stop()  # final checkpoint
    from tadpole.learner.checkpoints import latest_checkpoint

    ckpt = latest_checkpoint(server.learner.run_dir)
    assert ckpt is not None
    meta = json.loads((ckpt / "learner.json").read_text())
    assert meta["reward_stats"] == pytest.approx(stats)
    # Replaying the log would rebuild the same statistics: mark the checkpoint's copy, so the
    # restart shows it read them from the checkpoint.
    marked = {**stats, "count": stats["count"] + 100, "low": stats["low"] - 1.0,
              "high": stats["high"] + 1.0, "m2": stats["m2"] * 3.0}  # fmt: skip
    (ckpt / "learner.json").write_text(json.dumps({**meta, "reward_stats": marked}) + "\n")
    again, again_stub = learner(train=False, reward_norm=norm)
    assert again.learner.reward_stats.state() == pytest.approx(marked)
    from tadpole.common.normalization import RewardStats

    go_on = RewardStats.from_state(marked)  # the next episode is rescaled by them, updated
    nxt = episode("a", 3)
    put(again_stub, nxt)
    go_on.update(nxt.text_reward)
    replay = again.learner.replay
    start, length = replay._live[replay.episodes_added - 1]  # the newest episode's slots
    got = replay._reward[start : start + length].cpu().numpy()
    want = go_on.apply(nxt.text_reward, norm) + (nxt.reward - nxt.text_reward)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_overrides_are_typed_and_checked():
    from tadpole.learner.config import PRESETS

    cfg = apply_overrides(PRESETS["default"], ["seed_steps=10", "lr=3e-4"], "TD-MPC")
    assert (cfg.seed_steps, cfg.lr) == (10, 3e-4)
    with pytest.raises(ValueError, match="KEY=VALUE"):
        apply_overrides(cfg, ["nonsense=1"], "TD-MPC")
    with pytest.raises(ValueError, match="seed_steps is a int"):
        apply_overrides(cfg, ["seed_steps=ten"], "TD-MPC")
    tuples = [f.name for f in dataclasses.fields(cfg) if isinstance(getattr(cfg, f.name), tuple)]
    bools = [f.name for f in dataclasses.fields(cfg) if isinstance(getattr(cfg, f.name), bool)]
    if tuples:  # a tuple takes its values comma-separated, and only that many
        field, value = tuples[0], getattr(cfg, tuples[0])
        text = ",".join(str(v) for v in value)
        assert getattr(apply_overrides(cfg, [f"{field}={text}"], "TD-MPC"), field) == value
        with pytest.raises(ValueError, match=field):
            apply_overrides(cfg, [f"{field}={text},{text}"], "TD-MPC")
    if bools:
        field = bools[0]
        flipped = apply_overrides(cfg, [f"{field}={not getattr(cfg, field)}"], "TD-MPC")
        assert getattr(flipped, field) is (not getattr(cfg, field))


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


def test_act_plans_while_an_update_is_in_progress(learner, monkeypatch):
    """Acting never waits behind training: with an update held open, Act still answers."""
    from tadpole.learner.tdmpc import TDMPC

    in_update, release = threading.Event(), threading.Event()
    real_update = TDMPC.update

    def held_update(self, replay, step):
        in_update.set()
        assert release.wait(120), "the test never released the update"
        return real_update(self, replay, step)

    monkeypatch.setattr(TDMPC, "update", held_update)
    server, stub = learner()
    put(stub, episode("a", 0, steps=40))  # seed_steps reached: the trainer starts an update
    assert in_update.wait(60)
    version = server.learner._planner
    try:
        planned = act(stub, np.zeros((2, 5), np.float32))  # answered while the update waits
        assert not planned.random and list(planned.shape) == [2, 1]
        assert server.learner.updates == 0  # the update is still in progress
    finally:
        release.set()
    deadline = time.monotonic() + 60
    while server.learner.updates < 1 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.learner._planner is not version  # a fresh snapshot after the update


def test_a_dead_training_thread_turns_health_not_serving_and_the_learner_exits_1(
    tmp_path, monkeypatch
):
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from tadpole.learner import process
    from tadpole.learner.tdmpc import TDMPC

    def broken_update(self, replay, step):
        raise RuntimeError("injected: a broken update")

    monkeypatch.setattr(TDMPC, "update", broken_update)
    port_file = tmp_path / "port"
    config = LearnConfig(task=TASK, run_dir=str(tmp_path / "run"), port=0, set=SMALL,
                         preset="cpu-small", tensorboard=False,
                         port_file=str(port_file))  # fmt: skip
    servers: list[LearnerServer] = []
    real_server = process.LearnerServer

    def keep(config):
        servers.append(real_server(config))
        return servers[-1]

    monkeypatch.setattr(process, "LearnerServer", keep)
    code: list[int] = []
    thread = threading.Thread(target=lambda: code.append(process.run(config)))
    thread.start()
    try:
        deadline = time.monotonic() + 60
        while not port_file.exists():
            assert thread.is_alive() and time.monotonic() < deadline
            time.sleep(0.05)
        channel = grpc.insecure_channel(f"127.0.0.1:{int(port_file.read_text())}")
        stub = learner_pb2_grpc.LearnerServiceStub(channel)
        health = health_pb2_grpc.HealthStub(channel)
        check = health_pb2.HealthCheckRequest(service="tadpole.v1.LearnerService")
        assert health.Check(check, timeout=10).status == health_pb2.HealthCheckResponse.SERVING
        put(stub, episode("a", 0, steps=40))  # seeded: the first update raises
        assert servers[0].failed.wait(60)
        status = health.Check(check, timeout=10).status
        assert status == health_pb2.HealthCheckResponse.NOT_SERVING
        channel.close()
    finally:
        thread.join(120)
    assert code == [1]


def _checkpointed_learner(run_dir, **overrides):
    from tadpole.learner.core import Learner

    values = {"task": TASK, "run_dir": str(run_dir), "port": 0, "set": SMALL,
              "preset": "cpu-small", "tensorboard": False, "fsync": False,
              "checkpoint_every": 10**9}  # fmt: skip
    return Learner(LearnConfig(**{**values, **overrides}))


class _Crash(BaseException):
    """Stands in for SIGKILL: raised by the k-th file-system step of a checkpoint."""


def test_a_kill_at_any_point_of_a_checkpoint_resumes_from_a_whole_one(tmp_path, monkeypatch):
    import shutil

    from tadpole.learner.checkpoints import latest_checkpoint

    run_dir = tmp_path / "run"
    lr = _checkpointed_learner(run_dir)
    for i in range(3):
        lr.put_episode(episode("a", i))
    for _ in range(2):
        lr.train_step()
    lr.checkpoint()  # the old checkpoint: 2 updates
    lr.train_step()  # the new one will have 3
    steps = {"rename": os.rename, "replace": os.replace, "symlink": os.symlink,
             "rmtree": shutil.rmtree, "fsync": os.fsync, "unlink": os.unlink}  # fmt: skip
    outcomes = set()
    for k in range(100):
        count = [0]

        def step(name, real, count=count, k=k):
            def wrapped(*args, **kwargs):
                count[0] += 1
                if count[0] == k + 1:
                    raise _Crash(name)
                return real(*args, **kwargs)

            return wrapped

        for name, real in steps.items():
            target = shutil if name == "rmtree" else os
            monkeypatch.setattr(target, name, step(name, real))
        try:
            lr.checkpoint()
            crashed = False
        except _Crash:
            crashed = True
        finally:
            monkeypatch.undo()
        again = _checkpointed_learner(run_dir)
        assert again.updates in (2, 3), f"crash at step {k}: resumed with {again.updates} updates"
        outcomes.add(again.updates)
        again.close()
        if not crashed:
            break
        # Put the old checkpoint back as the newest for the next crash point.
        for p in run_dir.glob("checkpoint-*"):
            if json.loads((p / "learner.json").read_text())["updates"] == 3:
                shutil.rmtree(p)
        assert latest_checkpoint(run_dir) is not None
    else:
        raise AssertionError("the checkpoint never completed")
    assert outcomes == {2, 3} and k > 5  # both sides of the switch were hit
    assert (run_dir / "checkpoint" / "learner.json").exists()  # the pointer to the newest
    assert len(list(run_dir.glob("checkpoint-*"))) == 1  # older versions are gone
    lr.close()


def test_evaluation_rounds_every_eval_freq_steps_give_a_success_rate_with_its_count(learner):
    server, stub = learner(train=False, set=SMALL + ["eval_freq=40", "eval_episodes=3"])
    asked = [put(stub, episode("a", i)).request_eval for i in range(2)]  # 40 env steps
    assert asked == [False, True]  # the round opens at 40 steps
    asked += [put(stub, episode(w, 9, steps=1)).request_eval for w in ("b", "c", "d")]
    assert asked[2:] == [True, True, False]  # 3 episodes asked for, then no more
    for actor, success in (("a", True), ("b", False), ("c", True)):
        ep = episode(actor, 100, eval=True)
        ep.success[-1] = success
        put(stub, ep)
    ep = episode("final", 0, eval=True)  # an unasked (eval-only) actor: its own round
    put(stub, ep)
    server.stop()
    rows = list(csv.DictReader(open(server.learner.run_dir / "eval.csv")))
    assert [(r["source"], r["episodes"], r["successes"], r["success_rate"]) for r in rows] == [
        ("schedule", "3", "2", "0.6667"),
        ("final", "1", "0", "0.0000"),  # written at shutdown with its real count
    ]
    assert rows[0]["env_steps"] == "40" and [r["round"] for r in rows] == ["1", "2"]


def test_eval_success_is_the_last_steps_flag_and_eval_csv_also_gives_any_step(learner):
    """The authors' rule (train_mw.py): an episode succeeded if its LAST step did. Episodes
    whose middle and last flags differ tell it from the any-step rule, which is kept beside."""
    server, stub = learner(train=False, set=SMALL + ["eval_episodes=4"])
    cases = {  # actor: (middle step's flag, last step's flag)
        "a": (True, False),  # succeeded mid-way, then lost it: last 0, any 1
        "b": (False, True),  # last 1, any 1
        "c": (True, True),  # last 1, any 1
        "d": (False, False),  # last 0, any 0
    }
    for actor, (middle, last) in cases.items():
        ep = episode("eval-only", int(ord(actor)), eval=True)
        ep.success[:] = False
        ep.success[len(ep.success) // 2] = middle
        ep.success[-1] = last
        put(stub, ep)
    server.stop()
    (row,) = list(csv.DictReader(open(server.learner.run_dir / "eval.csv")))
    assert (row["episodes"], row["successes"], row["success_rate"]) == ("4", "2", "0.5000")
    assert (row["successes_any"], row["success_any_rate"]) == ("3", "0.7500")
    rows = list(csv.DictReader(open(server.learner.run_dir / "metrics.csv")))
    evals = [r for r in rows if r["kind"] == "eval"]
    assert sorted((float(r["success"]), float(r["success_any"])) for r in evals) == [
        (0.0, 0.0), (0.0, 1.0), (1.0, 1.0), (1.0, 1.0)
    ]  # fmt: skip


def test_the_learner_needs_its_token_when_it_has_one_and_health_stays_open(learner):
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    server, stub = learner(train=False, token="s3cret")
    with pytest.raises(grpc.RpcError) as e:
        act(stub, np.zeros((1, 5), np.float32))
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    channel = grpc.insecure_channel(f"127.0.0.1:{server.port}")
    health = health_pb2_grpc.HealthStub(channel)
    assert health.Check(health_pb2.HealthCheckRequest(), timeout=10).status == 1
    authed = learner_pb2_grpc.LearnerServiceStub(channel)
    info = authed.GetInfo(
        learner_pb2.LearnerInfoRequest(), metadata=[("authorization", "Bearer s3cret")], timeout=10
    )
    assert info.obs_dim == 5
    channel.close()
