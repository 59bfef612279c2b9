"""The HTTP endpoint on a real uvicorn (127.0.0.1, port 0), beside a real gRPC server.

Both protocols share one `ScoringCore` (one batcher): the app is built around the gRPC
`RewardServer`'s core, so the same seeds must give the same rewards over either, and the
queue that fills up over gRPC answers 429 over HTTP.
"""

from __future__ import annotations

import base64
import socket
import threading

import grpc
import httpx
import msgpack
import numpy as np
import pytest
from google.protobuf import json_format
from prometheus_client import REGISTRY
from prometheus_client.parser import text_string_to_metric_families

from tadpole.client import RewardClient
from tadpole.protos import reward_pb2, reward_pb2_grpc
from tadpole.server.http import HttpServer, Info, Metrics, create_app
from tadpole.server.mock import MockScorer

PROMPT = "a person standing"
MSGPACK = {"content-type": "application/msgpack"}


@pytest.fixture
def http():
    """Start the HTTP app around a core getter on port 0; returns an httpx client for it."""
    servers: list[HttpServer] = []
    clients: list[httpx.Client] = []

    def start(core, metrics: Metrics | None = None) -> httpx.Client:
        server = HttpServer(create_app(core, metrics=metrics), "127.0.0.1", 0)
        port = server.start()
        servers.append(server)
        client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30)
        clients.append(client)
        return client

    yield start
    for client in clients:
        client.close()
    for server in servers:
        server.stop()


def fields(batch: np.ndarray, **kw) -> dict:
    return {"prompt": PROMPT, "frames": batch.tobytes(), "shape": list(batch.shape), **kw}


def json_body(batch: np.ndarray, **kw) -> dict:
    body = fields(batch, **kw)
    if isinstance(body["frames"], bytes):
        body["frames"] = base64.b64encode(body["frames"]).decode()
    return body


def post_json(client: httpx.Client, batch: np.ndarray, **kw) -> httpx.Response:
    return client.post("/v1/score", json=json_body(batch, **kw))


def post_msgpack(client: httpx.Client, batch: np.ndarray, **kw) -> httpx.Response:
    return client.post("/v1/score", content=msgpack.packb(fields(batch, **kw)), headers=MSGPACK)


def arrays(body: dict) -> dict[str, np.ndarray]:
    return {
        "rewards": np.asarray(body["rewards"], np.float32),
        "align": np.asarray(body["align"], np.float32),
        "rec": np.asarray(body["rec"], np.float32),
        "seeds": np.asarray(body["seeds"], np.uint64),
        "timesteps": np.asarray(body["timesteps"], np.int32),
    }


def assert_same_as_grpc(grpc_result, body: dict, atol: float = 0.0) -> None:
    got = arrays(body)
    for name in ("rewards", "align", "rec"):
        np.testing.assert_allclose(got[name], getattr(grpc_result, name), atol=atol, rtol=0)
    np.testing.assert_array_equal(got["seeds"], grpc_result.seeds)
    np.testing.assert_array_equal(got["timesteps"], grpc_result.timesteps)


def assert_one_line(response: httpx.Response, status: int) -> str:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/json"
    detail = response.json()["detail"]
    assert isinstance(detail, str) and detail
    assert "\n" not in detail and "Traceback" not in detail
    return detail


def test_json_and_msgpack_give_the_grpc_rewards_on_the_mock(serve, http, frames):
    server = serve(scorer="mock")
    client = http(lambda: server.core)
    seeds = list(range(8))
    with RewardClient(f"127.0.0.1:{server.port}") as grpc_client:
        expected = grpc_client.score(frames, PROMPT, seeds)
        tuned = grpc_client.score(
            frames[:2], PROMPT, [3, 4], noise_range=(450, 460), w_rec=0.0, noise_samples=2
        )

    as_json = post_json(client, frames, seeds=seeds)
    assert as_json.status_code == 200 and as_json.headers["content-type"] == "application/json"
    assert_same_as_grpc(expected, as_json.json())

    as_msgpack = post_msgpack(client, frames, seeds=seeds)
    assert as_msgpack.status_code == 200
    assert as_msgpack.headers["content-type"] == "application/msgpack"
    assert_same_as_grpc(expected, msgpack.unpackb(as_msgpack.content))

    params = dict(seeds=[3, 4], noise_range={"low": 450, "high": 460}, w_rec=0.0, noise_samples=2)
    assert_same_as_grpc(tuned, post_json(client, frames[:2], **params).json())
    assert_same_as_grpc(tuned, msgpack.unpackb(post_msgpack(client, frames[:2], **params).content))

    # Accept picks the answer's encoding; seeds the server draws come back and reproduce.
    crossed = client.post(
        "/v1/score", json=json_body(frames[:3]), headers={"accept": "application/msgpack"}
    )
    assert crossed.headers["content-type"] == "application/msgpack"
    drawn = msgpack.unpackb(crossed.content)
    assert len(set(drawn["seeds"])) == 3
    again = post_json(client, frames[:3], seeds=drawn["seeds"]).json()
    assert again["rewards"] == drawn["rewards"]
    refused = client.post("/v1/score", json=json_body(frames[:1]), headers={"accept": "text/html"})
    assert "Accept" in assert_one_line(refused, 406)


def test_json_and_msgpack_give_the_grpc_rewards_on_the_tiny_model(serve, http, tiny_model, frames):
    server = serve(scorer="diffusion", model=tiny_model, device="cpu")
    client = http(lambda: server.core)
    seeds = [11, 12, 13]
    with RewardClient(f"127.0.0.1:{server.port}") as grpc_client:
        expected = grpc_client.score(frames[:3], PROMPT, seeds)
    assert_same_as_grpc(expected, post_json(client, frames[:3], seeds=seeds).json(), atol=1e-5)
    answer = post_msgpack(client, frames[:3], seeds=seeds)
    assert_same_as_grpc(expected, msgpack.unpackb(answer.content), atol=1e-5)


FRAME = np.zeros((2, 4, 4, 3), np.uint8)
GOOD_JSON = json_body(FRAME)

# name -> (JSON body changes, expected reason); the reasons of `parse_score_request` are
# also checked against what gRPC says for the same request.
BAD_JSON = {
    "seeds mismatch": ({"seeds": [1, 2, 3]}, "3 seeds for 2 frames: send none or one per frame"),
    "channel count": ({"shape": [2, 4, 4, 4]}, "3 channels"),
    "byte count": ({"frames": base64.b64encode(b"\0" * 5).decode()}, "needs 96"),
    "empty prompt": ({"prompt": "  "}, "prompt is empty"),
    "long prompt": ({"prompt": "a" * 513}, "the limit is 512"),
    "noise range": ({"noise_range": {"low": 500, "high": 400}}, "noise_range [500, 400)"),
    "weight": ({"w_align": -1.0}, "w_align must be finite"),
    "noise samples": ({"noise_samples": 17}, "noise_samples must be in [1, 16]"),
    # type errors, before the values are used
    "missing frames": ({"frames": None}, "frames: Field required"),
    "prompt type": ({"prompt": 5}, "prompt: Input should be a valid string"),
    "shape of bools": ({"shape": [True, 4, 4, 3]}, "shape.0: Input should be a valid integer"),
    "shape of floats": ({"shape": [2.0, 4, 4, 3]}, "shape.0: Input should be a valid integer"),
    "shape overflow": ({"shape": [2**40, 4, 4, 3]}, "shape.0: Input should be less than"),
    "negative seed": ({"seeds": [-1, 0]}, "seeds.0: Input should be greater than or equal to 0"),
    "seed overflow": ({"seeds": [2**64, 0]}, "seeds.0: Input should be less than"),
    "noise range type": ({"noise_range": [400, 500]}, "noise_range: Input should be an object"),
    "unknown key": ({"seed": [1, 2]}, "seed: Extra inputs are not permitted"),
    "bad base64": ({"frames": "not base64!"}, "frames: not valid base64"),
}


def test_bad_inputs_are_422_with_the_grpc_reason(serve, http):
    server = serve(scorer="mock")
    client = http(lambda: server.core)
    stub = reward_pb2_grpc.RewardServiceStub(grpc.insecure_channel(f"127.0.0.1:{server.port}"))
    for name, (changes, reason) in BAD_JSON.items():
        body = {**GOOD_JSON, **changes}
        body = {k: v for k, v in body.items() if v is not None}
        detail = assert_one_line(client.post("/v1/score", json=body), 422)
        assert reason in detail, (name, detail)
        if ":" not in reason:  # a value error: gRPC gives the very same reason
            proto = {**body, "frames": base64.b64decode(body["frames"])}
            if "noise_range" in proto:
                proto["noise_range"] = reward_pb2.NoiseRange(**proto["noise_range"])
            with pytest.raises(grpc.RpcError) as e:
                stub.Score(reward_pb2.ScoreRequest(**proto), timeout=5)
            assert e.value.details() == detail, name

    raw = {
        "invalid JSON": (b'{"prompt": ', {"content-type": "application/json"}, "Invalid JSON"),
        "not an object": (b"[1, 2]", {"content-type": "application/json"}, "an object"),
        "deep nesting": (b"[" * 100_000, {"content-type": "application/json"}, ""),
        "msgpack ext type": (msgpack.packb(msgpack.ExtType(5, b"x")), MSGPACK, "ext type"),
        "msgpack timestamp": (
            msgpack.packb({**fields(FRAME), "prompt": msgpack.Timestamp(1)}),
            MSGPACK,
            "prompt: Input should be a valid string",
        ),
        "msgpack int key": (msgpack.packb({1: 2}), MSGPACK, "map key"),
        "msgpack trailing": (msgpack.packb(fields(FRAME)) + b"\x00", MSGPACK, "extra data"),
        "msgpack frames str": (msgpack.packb(fields(FRAME, frames="abc")), MSGPACK, "bytes"),
        "msgpack not a map": (msgpack.packb([1, 2]), MSGPACK, "valid dictionary"),
        "msgpack many keys": (
            msgpack.packb({**fields(FRAME), **{f"k{i}": i for i in range(20)}}),
            MSGPACK,
            "max_map_len",
        ),
        "msgpack long str": (msgpack.packb(fields(FRAME, prompt="a" * 9000)), MSGPACK, "str"),
        "msgpack negative seed": (msgpack.packb(fields(FRAME, seeds=[-1, 0])), MSGPACK, "seeds.0"),
    }
    for name, (content, headers, reason) in raw.items():
        detail = assert_one_line(client.post("/v1/score", content=content, headers=headers), 422)
        assert reason in detail, (name, detail)

    for params, headers, reason in [
        ({"timeout_s": "-1"}, {}, "timeout_s: Input should be greater than 0"),
        ({"timeout_s": "inf"}, {}, "timeout_s: Input should be a finite number"),
        ({}, {"x-timeout-seconds": "soon"}, "x-timeout-seconds: Input should be a valid number"),
    ]:
        answer = client.post("/v1/score", json=GOOD_JSON, params=params, headers=headers)
        assert assert_one_line(answer, 422).startswith(reason)

    # ... and the server still serves.
    assert post_msgpack(client, FRAME).status_code == 200


def test_unsupported_content_type_is_415(serve, http):
    server = serve(scorer="mock")
    client = http(lambda: server.core)
    packed = msgpack.packb(fields(FRAME))
    for headers in ({"content-type": "text/plain"}, {}, {"content-type": "application/xml"}):
        assert "Content-Type" in assert_one_line(
            client.post("/v1/score", content=packed, headers=headers), 415
        )
    gzipped = {**MSGPACK, "content-encoding": "gzip"}
    assert "gzip" in assert_one_line(client.post("/v1/score", content=packed, headers=gzipped), 415)
    # parameters and the other msgpack names are fine
    ok = {"content-type": "application/x-msgpack; charset=binary"}
    assert client.post("/v1/score", content=packed, headers=ok).status_code == 200


def test_body_over_the_message_limit_is_413_by_header_and_by_length(serve, http):
    server = serve(scorer="mock", max_message_mb=0.01)  # 10485 bytes
    client = http(lambda: server.core)
    big = np.zeros((1, 60, 60, 3), np.uint8)  # 10800 bytes of frames
    assert "exceeds the 10485-byte limit" in assert_one_line(post_msgpack(client, big), 413)
    assert "exceeds" in assert_one_line(post_json(client, big), 413)

    packed = msgpack.packb(fields(big))

    def chunked():  # no Content-Length: the server counts what arrives
        for start in range(0, len(packed), 1000):
            yield packed[start : start + 1000]

    answer = client.post("/v1/score", content=chunked(), headers=MSGPACK)
    assert "content-length" not in answer.request.headers
    assert "exceeds the 10485-byte limit" in assert_one_line(answer, 413)
    assert post_msgpack(client, big[:, :50]).status_code == 200


def test_full_queue_is_429_across_protocols(serve, http, frames):
    from test_server_limits import GatedScorer, wait_until

    scorer = GatedScorer()
    server = serve(scorer_factory=lambda: scorer, max_batch=1, max_delay_ms=0, max_queue=1)
    client = http(lambda: server.core)
    stub = reward_pb2_grpc.RewardServiceStub(grpc.insecure_channel(f"127.0.0.1:{server.port}"))
    request = reward_pb2.ScoreRequest(
        prompt=PROMPT, frames=frames[:1].tobytes(), shape=[1, 64, 64, 3]
    )
    running = stub.Score.future(request, timeout=120)  # over gRPC: in the model
    assert scorer.entered.wait(60)
    queued: dict = {}
    thread = threading.Thread(target=lambda: queued.update(r=post_json(client, frames[:1])))
    thread.start()  # over HTTP: waiting in the same queue
    wait_until(lambda: server.core.batcher.depth == 1, "the HTTP request is queued")
    full = post_msgpack(client, frames[:1])
    assert "queue full" in assert_one_line(full, 429)
    assert full.headers["retry-after"] == "1"
    scorer.gate.set()
    thread.join(60)
    assert queued["r"].status_code == 200 and len(running.result().rewards) == 1


def test_deadline_is_504_and_the_work_is_dropped(serve, http, frames):
    from test_server_limits import GatedScorer, wait_until

    scorer = GatedScorer()
    server = serve(scorer_factory=lambda: scorer, max_batch=1, max_delay_ms=0)
    client = http(lambda: server.core)
    stub = reward_pb2_grpc.RewardServiceStub(grpc.insecure_channel(f"127.0.0.1:{server.port}"))
    request = reward_pb2.ScoreRequest(
        prompt=PROMPT, frames=frames[:1].tobytes(), shape=[1, 64, 64, 3]
    )
    blocker = stub.Score.future(request, timeout=120)
    assert scorer.entered.wait(60)
    by_header = client.post(
        "/v1/score", json=json_body(frames[:1]), headers={"x-timeout-seconds": "0.1"}
    )
    assert assert_one_line(by_header, 504) == "deadline passed before scoring"
    by_query = client.post("/v1/score", json=json_body(frames[:1]), params={"timeout_s": 0.05})
    assert assert_one_line(by_query, 504) == "deadline passed before scoring"
    # a client that hangs up while queued: its work is dropped too
    with pytest.raises(httpx.ReadTimeout):
        client.post("/v1/score", json=json_body(frames[:1]), timeout=0.1)
    queue = server.core.batcher._queue
    wait_until(
        lambda: len(queue) == 3 and all(p.future.cancelled() for p in queue),
        "the server dropped the three abandoned requests",
    )
    scorer.gate.set()
    blocker.result()
    assert post_json(client, frames[:1]).status_code == 200  # queued behind the dropped ones
    assert len(scorer.calls) == 2  # the blocker and the last request: the others were dropped


def test_503_while_loading_and_health_after(serve, http, frames):
    release = threading.Event()

    def slow_factory():
        release.wait(30)
        return MockScorer()

    server = serve(scorer_factory=slow_factory, wait=False)
    client = http(lambda: server.core)
    health = client.get("/healthz")
    assert health.status_code == 503 and health.json() == {"status": "NOT_SERVING"}
    assert "loading" in assert_one_line(post_json(client, frames[:1]), 503)
    assert "loading" in assert_one_line(client.get("/v1/info"), 503)
    assert client.get("/metrics").status_code == 200
    release.set()
    server.wait_ready(30)
    health = client.get("/healthz")
    assert health.status_code == 200 and health.json() == {"status": "SERVING"}
    assert post_json(client, frames[:1]).status_code == 200


def samples(client: httpx.Client) -> dict[tuple[str, tuple], float]:
    answer = client.get("/metrics")
    assert answer.status_code == 200 and answer.headers["content-type"].startswith("text/plain")
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(answer.text)
        for s in family.samples
    }


def test_metrics_count_requests_frames_and_batches(serve, http, frames):
    server = serve(scorer="mock")
    metrics = Metrics()
    client = http(lambda: server.core, metrics=metrics)
    assert post_json(client, frames).status_code == 200
    assert post_msgpack(client, frames[:1]).status_code == 200
    assert post_json(client, frames, seeds=[1]).status_code == 422
    with RewardClient(f"127.0.0.1:{server.port}") as grpc_client:
        grpc_client.score(frames[:2], PROMPT)  # the shared batcher: counted as a batch
    metrics.observe_request("grpc", "OK", 0.01, 2)  # what the gRPC shell can report
    got = samples(client)
    http_ok = (("code", "200"), ("protocol", "http"))
    assert got[("tadpole_requests_total", http_ok)] == 2
    assert got[("tadpole_requests_total", (("code", "422"), ("protocol", "http")))] == 1
    assert got[("tadpole_requests_total", (("code", "OK"), ("protocol", "grpc")))] == 1
    assert got[("tadpole_frames_scored_total", (("protocol", "http"),))] == 9
    assert got[("tadpole_request_seconds_count", (("protocol", "http"),))] == 3
    assert got[("tadpole_batch_units_count", ())] == 3
    assert got[("tadpole_batch_units_sum", ())] == 11
    assert got[("tadpole_batch_units_bucket", (("le", "8.0"),))] == 3
    assert got[("tadpole_batch_requests_count", ())] == 3
    assert got[("tadpole_queue_depth", ())] == 0
    # each Metrics has its own registry; the process-wide one is untouched
    assert REGISTRY.get_sample_value("tadpole_requests_total", dict(http_ok)) is None
    assert "tadpole_requests_total{" not in Metrics().render().decode()


def test_info_is_get_info_as_json(serve, http):
    server = serve(scorer="mock", max_batch=7, max_request_frames=9)
    client = http(lambda: server.core)
    stub = reward_pb2_grpc.RewardServiceStub(grpc.insecure_channel(f"127.0.0.1:{server.port}"))
    info = client.get("/v1/info")
    assert info.status_code == 200
    body = info.json()
    proto = stub.GetInfo(reward_pb2.GetInfoRequest(), timeout=5)
    assert body == json_format.MessageToDict(
        proto, preserving_proto_field_name=True, always_print_fields_with_no_presence=True
    )
    assert body["limits"]["max_batch"] == 7 and body["limits"]["max_request_frames"] == 9
    assert body["scorer"] == "mock" and body["noise_range"] == {"low": 400, "high": 500}
    Info.model_validate(body)  # the documented response model is what is sent
    assert set(Info.model_fields) == {f.name for f in reward_pb2.Info.DESCRIPTOR.fields}


def test_openapi_documents_both_body_encodings(serve, http):
    server = serve(scorer="mock")
    client = http(lambda: server.core)
    spec = client.get("/openapi.json").json()
    schemas = spec["components"]["schemas"]

    def resolve(node: dict) -> dict:
        return schemas[node["$ref"].rsplit("/", 1)[1]]

    score = spec["paths"]["/v1/score"]["post"]
    content = score["requestBody"]["content"]
    assert set(content) == {"application/json", "application/msgpack"}
    as_json, as_msgpack = (
        resolve(content["application/json"]["schema"]),
        resolve(content["application/msgpack"]["schema"]),
    )
    assert as_json["properties"]["frames"]["type"] == "string"
    assert "base64" in as_json["properties"]["frames"]["description"]
    assert as_msgpack["properties"]["frames"]["format"] == "binary"
    proto_fields = {f.name for f in reward_pb2.ScoreRequest.DESCRIPTOR.fields}
    assert set(as_json["properties"]) == set(as_msgpack["properties"]) == proto_fields
    assert {"prompt", "frames", "shape"} <= set(as_json["required"])
    assert "NoiseRange" in schemas
    ok = score["responses"]["200"]["content"]
    assert set(ok) == {"application/json", "application/msgpack"}
    response = resolve(ok["application/msgpack"]["schema"])
    assert set(response["properties"]) == {
        f.name for f in reward_pb2.ScoreResponse.DESCRIPTOR.fields
    }
    assert {"413", "415", "422", "429", "503", "504"} <= set(score["responses"])
    assert (
        resolve(score["responses"]["422"]["content"]["application/json"]["schema"])
        == (schemas["Error"])
    )
    names = {p["name"] for p in score["parameters"]}
    assert names == {"timeout_s", "x-timeout-seconds"}
    assert {"/v1/info", "/healthz", "/metrics"} <= set(spec["paths"])
    docs = client.get("/docs")
    assert docs.status_code == 200 and "text/html" in docs.headers["content-type"]


def test_http_server_reports_the_port_and_refuses_a_taken_one(serve):
    server = serve(scorer="mock")
    first = HttpServer(create_app(lambda: server.core), "127.0.0.1", 0)
    port = first.start()
    try:
        assert port > 0
        with pytest.raises(OSError):
            HttpServer(create_app(lambda: server.core), "127.0.0.1", port).start()
    finally:
        first.stop()


# -- hostile clients (issue #14) -------------------------------------------------------------


def raw_connection(port: int) -> socket.socket:
    conn = socket.create_connection(("127.0.0.1", port), timeout=60)
    return conn


def closed_by_server(conn: socket.socket) -> bool:
    """Block until the server closes the connection (True) or answers something (False).

    The 60 s socket timeout only detects a server that never closes (the bug)."""
    try:
        return conn.recv(65536) == b""
    except ConnectionResetError:
        return True


def test_a_half_sent_request_head_is_closed_after_the_header_timeout(serve):
    """Before: heads that never finished stayed open for good (20,000 of them exhausted the
    file descriptors)."""
    server = serve(scorer="mock")
    http_server = HttpServer(create_app(lambda: server.core), header_timeout_s=0.3)
    port = http_server.start()
    try:
        silent = raw_connection(port)  # sends nothing at all
        half = raw_connection(port)
        half.sendall(b"POST /v1/score HTTP/1.1\r\nHost: x\r\nContent-Type: applic")
        assert closed_by_server(silent) and closed_by_server(half)
        kept = raw_connection(port)  # keep-alive: the next head gets the same bound
        kept.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        answer = b""
        while b"SERVING" not in answer:  # head and body may come in two reads
            chunk = kept.recv(65536)
            assert chunk, answer
            answer += chunk
        kept.sendall(b"GET /healthz HTTP/1.1\r\nHost")
        assert closed_by_server(kept)
    finally:
        http_server.stop()


def test_a_body_shorter_than_its_content_length_is_408(serve):
    """Before: a body that never arrived held the request (and its connection) forever."""
    server = serve(scorer="mock", http_body_timeout_s=0.3)
    http_server = HttpServer(create_app(lambda: server.core))
    port = http_server.start()
    try:
        conn = raw_connection(port)
        conn.sendall(
            b"POST /v1/score HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b'Content-Length: 1000\r\n\r\n{"prompt": '
        )
        answer = b""
        while b"not received within" not in answer:  # head and body may come in two reads
            chunk = conn.recv(65536)
            if not chunk:
                break
            answer += chunk
        assert answer.startswith(b"HTTP/1.1 408") and b"not received within 0.3 s" in answer
        assert server.core.admission.bytes == 0  # its reserved bytes were released
    finally:
        http_server.stop()


def test_a_connection_past_the_bound_evicts_the_one_waiting_longest_for_a_head(serve):
    """(Connections inside a request are never evicted: tests/test_http_hostile.py.)"""
    server = serve(scorer="mock")
    http_server = HttpServer(create_app(lambda: server.core), max_connections=3)
    port = http_server.start()
    try:
        held = [raw_connection(port) for _ in range(3)]
        for conn in held:
            conn.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")  # and no more
        from test_server_limits import wait_until

        state = http_server.server.server_state
        wait_until(
            lambda: len(state.connections) == 3 and all(c._heard for c in state.connections),
            "the server read the three half heads",
        )
        extra = raw_connection(port)
        assert closed_by_server(held[0])  # the oldest stalled one made room
        extra.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        answer = b""
        while chunk := extra.recv(65536):
            answer += chunk
        assert answer.startswith(b"HTTP/1.1 200") and b"SERVING" in answer
        for conn in held:
            conn.close()
        wait_until(lambda: not state.connections, "the server saw the clients close")
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:
            assert client.get("/healthz").status_code == 200
    finally:
        http_server.stop()


def test_accept_failures_are_logged_as_one_rate_limited_line(monkeypatch, caplog):
    """Before: each failed accept (EMFILE) logged a traceback: 57k of them, 25 MB, in
    seconds."""
    import asyncio

    from tadpole.server.http import guard
    from tadpole.server.http import server as http_module

    monkeypatch.setattr(http_module, "_LOOP_LOG", guard.RateLimitedLog(every_s=3600))
    loop = asyncio.new_event_loop()
    try:
        context = {
            "message": "socket.accept() out of system resource",
            "exception": OSError(24, "Too many open files"),
        }
        with caplog.at_level("WARNING", logger="tadpole.server.http"):
            for _ in range(1000):
                http_module._quiet_loop_errors(loop, context)
    finally:
        loop.close()
    records = [r for r in caplog.records if r.name == "tadpole.server.http"]
    assert len(records) == 1 and records[0].exc_info is None
    assert "Too many open files" in records[0].getMessage()


def test_request_bytes_in_flight_are_bounded_across_protocols(serve, http):
    """Before: 8 concurrent 55 MB bodies took RSS from 291 to 1,871 MB."""
    from test_server_limits import GatedScorer

    scorer = GatedScorer()
    server = serve(scorer_factory=lambda: scorer, max_inflight_mb=0.5, max_message_mb=0.4)
    client = http(lambda: server.core)
    big = np.zeros((1, 300, 300, 3), np.uint8)  # 270 KB: two do not fit in 512 KiB
    stub = reward_pb2_grpc.RewardServiceStub(grpc.insecure_channel(f"127.0.0.1:{server.port}"))
    held = stub.Score.future(
        reward_pb2.ScoreRequest(prompt=PROMPT, frames=big.tobytes(), shape=[1, 300, 300, 3]),
        timeout=120,
    )
    assert scorer.entered.wait(60)
    refused = post_msgpack(client, big)
    assert "request bytes are in flight" in assert_one_line(refused, 429)
    scorer.gate.set()
    assert len(held.result().rewards) == 1
    assert post_msgpack(client, big).status_code == 200


def test_openapi_states_every_per_field_limit(serve, http):
    """Before: an empty prompt or an empty shape was schema-valid but refused."""
    import jsonschema

    server = serve(scorer="mock", max_request_frames=9, max_frame_side=128, max_batch=8)
    spec = http(lambda: server.core).get("/openapi.json").json()
    schemas = spec["components"]["schemas"]
    schema = {**schemas["ScoreRequestJson"], "components": {"schemas": schemas}}
    validator = jsonschema.Draft202012Validator(schema)
    good = json_body(np.zeros((1, 8, 8, 3), np.uint8))
    assert validator.is_valid(good)
    for bad in (
        {"prompt": ""},
        {"prompt": "   "},
        {"prompt": "a" * 513},
        {"shape": []},
        {"shape": [10, 8, 8, 3]},
        {"shape": [1, 129, 8, 3]},
        {"shape": [1, 8, 8, 4]},
        {"noise_samples": 9},
        {"w_align": -1.0},
        {"variant": "nonsense"},
        {"seeds": list(range(10))},
    ):
        assert not validator.is_valid({**good, **bad}), bad


FRAMES_ROUTES = {
    "/v1/score": json_body,
    "/v1/explain": lambda batch: {
        "prompt": PROMPT,
        "frames": base64.b64encode(batch.tobytes()).decode(),
        "shape": list(batch.shape),
        "seeds": ["0"] * len(batch),
        "noise_levels": [500],
    },
}


@pytest.mark.parametrize("path", sorted(FRAMES_ROUTES))
def test_every_frames_route_keeps_one_lifecycle(path, serve, http, frames):
    """`/v1/score` and `/v1/explain` go through one lifecycle (`http/lifecycle.py`): 503 while
    loading, 415 before the body is read, the deadline of `timeout_s` or `X-Timeout-Seconds`
    (before: explain ignored the header), and a slot given back whatever the answer."""
    from test_server_limits import GatedScorer, wait_until

    body = FRAMES_ROUTES[path]
    assert assert_one_line(http(lambda: None).post(path, json=body(frames[:1])), 503)
    scorer = GatedScorer()
    server = serve(scorer_factory=lambda: scorer, max_batch=1, max_delay_ms=0)
    app = create_app(lambda: server.core)
    http_server = HttpServer(app, "127.0.0.1", 0)
    port = http_server.start()
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:
            wrong = client.post(path, content=b"x", headers={"content-type": "text/plain"})
            assert assert_one_line(wrong, 415).startswith("Content-Type must be")
            stub = reward_pb2_grpc.RewardServiceStub(
                grpc.insecure_channel(f"127.0.0.1:{server.port}")
            )
            request = reward_pb2.ScoreRequest(
                prompt=PROMPT, frames=frames[:1].tobytes(), shape=[1, 64, 64, 3]
            )
            blocker = stub.Score.future(request, timeout=120)
            assert scorer.entered.wait(60)
            for late in (
                client.post(path, json=body(frames[:1]), headers={"x-timeout-seconds": "0.1"}),
                client.post(path, json=body(frames[:1]), params={"timeout_s": 0.05}),
            ):
                assert assert_one_line(late, 504) == "deadline passed before scoring"
            scorer.gate.set()
            blocker.result()
            assert client.post(path, json=body(frames[:1])).status_code == 200
            slots = app.state.admission.slots
            wait_until(lambda: slots.in_use == 0, "every HTTP scoring slot was given back")
    finally:
        http_server.stop()
