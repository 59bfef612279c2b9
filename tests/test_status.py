"""One status table (`tadpole.common.status`) on every path: unary Score, HTTP, the video
service and the learner's Act give one answer per cause, on real servers on port 0."""

from __future__ import annotations

import threading
from concurrent import futures

import grpc
import httpx
import numpy as np
import pytest

from tadpole.common.batcher import BatcherClosed, DeadlineExpired, QueueFull
from tadpole.common.status import (
    NO_DEADLINE_S,
    InvalidRequest,
    NotReady,
    SessionLimit,
    deadline_of,
    status_for,
)
from tadpole.common.wire import WireError
from tadpole.protos import (
    learner_pb2,
    learner_pb2_grpc,
    reward_pb2,
    reward_pb2_grpc,
    video_pb2,
    video_pb2_grpc,
)

PROMPT = "a person standing"

TABLE = [
    (InvalidRequest("prompt is empty"), "INVALID_ARGUMENT", 422, "prompt is empty"),
    (WireError("frames must have 3 channels"), "INVALID_ARGUMENT", 422, "3 channels"),
    (QueueFull("1024 requests queued"), "RESOURCE_EXHAUSTED", 429, "retry with backoff"),
    (SessionLimit("the limit is 2"), "RESOURCE_EXHAUSTED", 429, "the limit is 2"),
    (DeadlineExpired(), "DEADLINE_EXCEEDED", 504, "deadline passed before scoring"),
    (futures.TimeoutError(), "DEADLINE_EXCEEDED", 504, "deadline passed before scoring"),
    (futures.CancelledError(), "CANCELLED", 499, "cancelled"),
    (BatcherClosed(), "UNAVAILABLE", 503, "the server is shutting down"),
    (NotReady("the model is still loading"), "UNAVAILABLE", 503, "still loading; retry"),
    (RuntimeError("secret\ntraceback"), "INTERNAL", 500, "scoring failed: RuntimeError"),
]


@pytest.mark.parametrize("error,code,http,detail", TABLE)
def test_each_exception_has_one_grpc_code_and_one_http_status(error, code, http, detail):
    status = status_for(error)
    assert (status.code, status.http) == (code, http)
    assert detail in status.detail and "\n" not in status.detail
    assert "secret" not in status.detail  # INTERNAL names the type, never the message
    assert grpc.StatusCode[status.code]  # a real gRPC code name


def test_one_deadline_helper():
    class Call:
        def __init__(self, remaining):
            self.remaining = remaining

        def time_remaining(self):
            return self.remaining

    assert deadline_of(Call(None)) is None
    assert deadline_of(Call(NO_DEADLINE_S * 10)) is None  # gRPC's "no deadline"
    assert deadline_of(Call(5.0)) is not None


def test_a_closed_batcher_is_unavailable_503_on_every_scoring_path(serve):
    """Unary Score (was INTERNAL with a stack trace), HTTP and the video clip: one answer."""
    from tadpole.server.http import HttpServer, create_app

    server = serve(video_scorer="mock")
    server.wait_ready(60)
    http = HttpServer(create_app(lambda: server.core), "127.0.0.1", 0)
    port = http.start()
    try:
        assert server.core is not None and server.video_core is not None
        server.core.close()
        server.video_core.close_all()
        frames = np.zeros((1, 16, 16, 3), np.uint8)
        with grpc.insecure_channel(f"127.0.0.1:{server.port}") as channel:
            with pytest.raises(grpc.RpcError) as unary:
                reward_pb2_grpc.RewardServiceStub(channel).Score(
                    reward_pb2.ScoreRequest(
                        prompt=PROMPT, frames=frames.tobytes(), shape=list(frames.shape)
                    ),
                    timeout=30,
                )
            with pytest.raises(grpc.RpcError) as clip:
                video_pb2_grpc.VideoRewardServiceStub(channel).ScoreClip(
                    video_pb2.ScoreClipRequest(
                        prompt=PROMPT,
                        frames=frames.tobytes(),
                        shape=list(frames.shape),
                        window=1,
                        stride=1,
                    ),
                    timeout=30,
                )
        body = {"prompt": PROMPT, "frames": frames.tobytes(), "shape": list(frames.shape)}
        import msgpack

        answer = httpx.post(
            f"http://127.0.0.1:{port}/v1/score",
            content=msgpack.packb(body),
            headers={"content-type": "application/msgpack"},
            timeout=30,
        )
    finally:
        http.stop()
    for e in (unary, clip):
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE, e.value.details()
        assert e.value.details() == "the server is shutting down"
    assert answer.status_code == 503 and answer.json()["detail"] == "the server is shutting down"


class _FailingPlanner:
    """Stands in for the Learner (only what LearnerServicer reads): its planner raises, or
    holds every batch until released."""

    obs_dim = 3
    weights_version = 0

    def __init__(self, hold: threading.Event | None = None):
        self.hold = hold
        self.entered = threading.Event()

    def act_batch(self, items):
        self.entered.set()
        if self.hold is not None:
            self.hold.wait(30)
            return [(np.zeros((len(i.env_ids), 1), np.float32), False) for i in items]
        raise RuntimeError("the planner diverged\nwith a traceback")


def _act_server(learner):
    from tadpole.learner.config import LearnConfig
    from tadpole.learner.servicer import LearnerServicer

    servicer = LearnerServicer(learner, LearnConfig())  # type: ignore[arg-type]
    server = grpc.server(futures.ThreadPoolExecutor(4))
    learner_pb2_grpc.add_LearnerServiceServicer_to_server(servicer, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    return server, servicer, f"127.0.0.1:{port}"


def _act(address: str, timeout: float, rows: int = 1):
    request = learner_pb2.ActRequest(
        actor_id="actor-0",
        states=np.zeros((rows, 3), "<f4").tobytes(),
        shape=[rows, 3],
        env_ids=list(range(rows)),
    )
    with grpc.insecure_channel(address) as channel:
        return learner_pb2_grpc.LearnerServiceStub(channel).Act(request, timeout=timeout)


def test_act_planner_error_is_internal_with_a_one_line_reason():
    server, servicer, address = _act_server(_FailingPlanner())
    try:
        with pytest.raises(grpc.RpcError) as e:
            _act(address, timeout=30)
    finally:
        server.stop(0)
        servicer.batcher.close()
    assert e.value.code() == grpc.StatusCode.INTERNAL
    assert e.value.details() == "planning failed: RuntimeError"


def test_act_on_a_closed_batcher_is_unavailable():
    server, servicer, address = _act_server(_FailingPlanner())
    servicer.batcher.close()
    try:
        with pytest.raises(grpc.RpcError) as e:
            _act(address, timeout=30)
    finally:
        server.stop(0)
    assert e.value.code() == grpc.StatusCode.UNAVAILABLE
    assert e.value.details() == "the server is shutting down"
