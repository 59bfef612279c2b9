"""Issue #22's probes 3, 4 and 7a on a real learner over gRPC: an episode is checked against
the learner's config before anything is written, a resume quarantines what it refuses, and a
full disk stores nothing twice."""

from __future__ import annotations

import dataclasses
import os

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from test_learner import TASK, episode, learner, put  # noqa: F401 (learner: a fixture)

from tadpole.common.episodes import Episode, encode_record
from tadpole.learner import episode_log
from tadpole.learner.episode_log import EpisodeLog
from tadpole.protos import learner_pb2


def poisoned(kind: str) -> Episode:
    ep = episode("a", 0)
    if kind == "action 1.5":
        return dataclasses.replace(ep, action=np.full_like(ep.action, 1.5))
    if kind == "20000 steps":
        return episode("a", 0, steps=20_000)
    if kind == "60 KB actor id":
        return episode("x" * 60_000, 0)
    if kind == "wrong obs_dim":
        return dataclasses.replace(ep, obs=np.zeros((ep.steps + 1, 6), np.float32))
    raise AssertionError(kind)


def serving(port: int) -> bool:
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        health = health_pb2_grpc.HealthStub(channel)
        answer = health.Check(health_pb2.HealthCheckRequest(service=""), timeout=30)
    return answer.status == health_pb2.HealthCheckResponse.SERVING


@pytest.mark.parametrize("kind", ["action 1.5", "20000 steps", "60 KB actor id", "wrong obs_dim"])
def test_a_poisoned_episode_is_refused_before_it_is_written(learner, tmp_path, kind):  # noqa: F811
    """Before: an action of 1.5 was logged and then bricked every resume; a 20,000-step
    episode (the task has 500) and a 60 KB actor id were accepted."""
    server, stub = learner(train=False)
    log = tmp_path / "run" / "episodes.log"
    with pytest.raises(grpc.RpcError) as e:
        put(stub, poisoned(kind))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    detail = e.value.details()
    assert detail.startswith("bad episode: ") and "\n" not in detail and len(detail) <= 300
    assert log.stat().st_size == 0  # nothing was written
    assert put(stub, episode("b", 0)).env_steps == 20
    server.stop(0)
    server, stub = learner(train=False)  # restarted on the same run folder
    assert serving(server.port)
    assert put(stub, episode("b", 1)).env_steps == 40
    assert [ep.actor_id for ep in EpisodeLog(log, readonly=True)] == ["b", "b"]


def test_the_refusal_names_the_field_and_the_value(learner):  # noqa: F811
    server, stub = learner(train=False)
    reasons = {}
    for kind in ("action 1.5", "20000 steps", "60 KB actor id", "wrong obs_dim"):
        with pytest.raises(grpc.RpcError) as e:
            put(stub, poisoned(kind))
        reasons[kind] = e.value.details()
    assert "action 1.5 is outside [-1, 1]" in reasons["action 1.5"]
    assert "20000 steps" in reasons["20000 steps"] and "at most 500" in reasons["20000 steps"]
    assert "actor_id has 60000 characters; the limit is 128" in reasons["60 KB actor id"]
    assert "obs_dim 6" in reasons["wrong obs_dim"]


def test_a_resume_quarantines_a_bad_record_and_serves(learner, tmp_path, caplog):  # noqa: F811
    """A run folder whose log holds a bad record (written before the check existed) resumes:
    the record is quarantined in one line and the learner serves and accepts episodes."""
    run = tmp_path / "run"
    run.mkdir()
    bad = dataclasses.replace(episode("a", 1), action=np.full((20, 1), 1.5, np.float32))
    records = [encode_record(ep) for ep in (episode("a", 0), bad, episode("a", 2))]
    (run / "episodes.log").write_bytes(b"".join(records))
    with caplog.at_level("WARNING", logger="tadpole.learner.episode_log"):
        server, stub = learner(train=False)
    assert serving(server.port)
    lines = [r.getMessage() for r in caplog.records if "quarantined" in r.getMessage()]
    assert len(lines) == 1 and "action 1.5 is outside [-1, 1]" in lines[0]
    assert len(list((run / "quarantine").iterdir())) == 1
    info = stub.GetInfo(learner_pb2.LearnerInfoRequest(), timeout=30)
    assert info.env_steps == 40  # the two good episodes
    assert put(stub, episode("a", 3)).env_steps == 60


def test_a_full_disk_refuses_with_unavailable_and_the_retry_stores_once(
    learner,  # noqa: F811
    tmp_path,
    monkeypatch,
):
    from test_episode_log import FullDisk

    server, stub = learner(train=False)
    monkeypatch.setattr(episode_log.os, "pwrite", FullDisk(os.pwrite))
    with pytest.raises(grpc.RpcError) as e:
        put(stub, episode("a", 0))
    assert e.value.code() == grpc.StatusCode.UNAVAILABLE  # the actor retries UNAVAILABLE
    assert "No space left on device" in e.value.details()
    ack = put(stub, episode("a", 0))
    assert (ack.duplicate, ack.env_steps) == (False, 20)
    assert put(stub, episode("a", 0)).duplicate
    stored = list(EpisodeLog(tmp_path / "run" / "episodes.log", readonly=True))
    assert [(ep.actor_id, ep.episode) for ep in stored] == [("a", 0)]
