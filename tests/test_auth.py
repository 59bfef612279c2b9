"""Shared-token auth and TLS on both protocols: real servers on port 0, real sockets.

The certificates are self-signed and made in the test with the `openssl` command.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import signal
import ssl
import subprocess
import sys
import time

import grpc
import httpx
import msgpack
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from PIL import Image
from prometheus_client.parser import text_string_to_metric_families

from tadpole.client import AsyncRewardClient, RewardClient
from tadpole.common.auth import MALFORMED, MISSING, WRONG, bearer_reason, token_matches
from tadpole.protos import reward_pb2, reward_pb2_grpc
from tadpole.server.http import HttpServer, Metrics, create_app
from tadpole.server.mock import MockScorer
from tadpole.server.scorer import ScoreJob
from tadpole.server.service import RewardServer, ServeConfig

PROMPT = "a person standing"
TOKEN = "s3cret-Token_42"


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> dict[str, str]:
    """A self-signed certificate for localhost/127.0.0.1 with its key, and an unrelated one."""
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command to make a self-signed certificate")
    folder = tmp_path_factory.mktemp("tls")
    paths = {}
    for name in ("server", "other"):
        cert, key = folder / f"{name}.pem", folder / f"{name}-key.pem"
        subprocess.run(
            ["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1"]
            + ["-nodes", "-keyout", str(key), "-out", str(cert), "-days", "1"]
            + ["-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
            check=True,
            capture_output=True,
        )
        paths[name], paths[f"{name}_key"] = str(cert), str(key)
    return paths


@pytest.fixture
def http():
    """Start HTTP apps around a RewardServer's core; stops them at the end of the test."""
    servers: list[HttpServer] = []

    def start(server: RewardServer, *, token=None, metrics=None, tls_cert=None, tls_key=None):
        app = create_app(lambda: server.core, metrics=metrics, token=token)
        http_server = HttpServer(app, "127.0.0.1", 0, tls_cert=tls_cert, tls_key=tls_key)
        http_server.start()
        servers.append(http_server)
        return f"{http_server.scheme}://127.0.0.1:{http_server.port}"

    yield start
    for server in servers:
        server.stop()


def address(server) -> str:
    return f"127.0.0.1:{server.port}"


def direct_rewards(frames: np.ndarray, seeds) -> np.ndarray:
    job = ScoreJob(frames, PROMPT, np.asarray(list(seeds), np.uint64))
    return MockScorer().score([job])[0].reward


def msgpack_body(frames: np.ndarray, seeds) -> bytes:
    fields = {"prompt": PROMPT, "frames": frames.tobytes(), "shape": list(frames.shape)}
    return msgpack.packb({**fields, "seeds": list(seeds)})


def post(client: httpx.Client, frames: np.ndarray, seeds, headers=None) -> httpx.Response:
    headers = {"content-type": "application/msgpack", **(headers or {})}
    return client.post("/v1/score", content=msgpack_body(frames, seeds), headers=headers)


def unauthenticated(call) -> str:
    with pytest.raises(grpc.RpcError) as e:
        call()
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    details = e.value.details()
    assert details and "\n" not in details
    return details


# --- the token check -----------------------------------------------------------------------


def test_bearer_reason_and_constant_time_match():
    assert bearer_reason(TOKEN, f"Bearer {TOKEN}") is None
    assert bearer_reason(TOKEN, f"bearer  {TOKEN} ") is None
    assert bearer_reason(TOKEN, None) == MISSING
    assert bearer_reason(TOKEN, "") == MISSING
    assert bearer_reason(TOKEN, f"Basic {TOKEN}") == MALFORMED
    assert bearer_reason(TOKEN, "Bearer") == MALFORMED
    assert bearer_reason(TOKEN, "Bearer wrong") == WRONG
    assert bearer_reason(TOKEN, f"Bearer {TOKEN}x") == WRONG
    assert token_matches("a", "a") and not token_matches("a", "ab")


def test_grpc_token_missing_wrong_and_right(serve, frames):
    server = serve(scorer="mock", token=TOKEN)
    target = address(server)
    with RewardClient(target, timeout_s=5) as anonymous:
        assert unauthenticated(lambda: anonymous.score(frames[:1], PROMPT, [1])) == MISSING
        assert unauthenticated(lambda: anonymous.info()) == MISSING
        anonymous.wait_ready(5)  # health stays open
    with RewardClient(target, timeout_s=5, token="wrong") as wrong:
        assert unauthenticated(lambda: wrong.score(frames[:1], PROMPT, [1])) == WRONG
    stub = reward_pb2_grpc.RewardServiceStub(grpc.insecure_channel(target))
    request = reward_pb2.ScoreRequest(
        prompt=PROMPT, frames=frames[:1].tobytes(), shape=[1, 64, 64, 3]
    )
    basic = (("authorization", f"Basic {TOKEN}"),)
    assert unauthenticated(lambda: stub.Score(request, timeout=5, metadata=basic)) == MALFORMED
    with RewardClient(target, timeout_s=5, token=TOKEN) as client:
        result = client.score(frames[:3], PROMPT, [1, 2, 3])
        assert client.info().scorer == "mock"
    np.testing.assert_allclose(result.rewards, direct_rewards(frames[:3], [1, 2, 3]), rtol=1e-6)
    assert server.core.batcher.stats.items == 1  # refused requests never reached the batcher


def test_grpc_health_and_reflection_stay_open(serve):
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    server = serve(scorer="mock", token=TOKEN)
    channel = grpc.insecure_channel(address(server))
    health = health_pb2_grpc.HealthStub(channel)
    for service in ("", "tadpole.v1.RewardService"):
        status = health.Check(health_pb2.HealthCheckRequest(service=service), timeout=5)
        assert status.status == health_pb2.HealthCheckResponse.SERVING
    stub = reflection_pb2_grpc.ServerReflectionStub(channel)
    answers = stub.ServerReflectionInfo(
        iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=5
    )
    names = {s.name for r in answers for s in r.list_services_response.service}
    assert "tadpole.v1.RewardService" in names


def test_async_client_sends_the_token(serve, frames):
    server = serve(scorer="mock", token=TOKEN)

    async def main():
        async with AsyncRewardClient(address(server), timeout_s=5) as anonymous:
            with pytest.raises(grpc.RpcError) as e:
                await anonymous.score(frames[:1], PROMPT, [1])
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
        async with AsyncRewardClient(address(server), timeout_s=5, token=TOKEN) as client:
            return await client.score(frames[:2], PROMPT, [4, 5])

    result = asyncio.run(main())
    np.testing.assert_allclose(result.rewards, direct_rewards(frames[:2], [4, 5]), rtol=1e-6)


def test_without_a_server_token_no_token_is_needed(serve, http, frames):
    server = serve(scorer="mock")
    with RewardClient(address(server)) as client, RewardClient(address(server), token="x") as t:
        np.testing.assert_array_equal(
            client.score(frames[:2], PROMPT, [1, 2]).rewards,
            t.score(frames[:2], PROMPT, [1, 2]).rewards,
        )
    with httpx.Client(base_url=http(server), timeout=10) as web:
        assert post(web, frames[:1], [1]).status_code == 200
        assert post(web, frames[:1], [1], {"authorization": "Bearer x"}).status_code == 200


def test_http_token_missing_wrong_and_right(serve, http, frames):
    metrics = Metrics()
    server = serve(scorer="mock", token=TOKEN)
    with httpx.Client(base_url=http(server, token=TOKEN, metrics=metrics), timeout=10) as web:
        missing = post(web, frames[:1], [1])
        wrong = post(web, frames[:1], [1], {"authorization": "Bearer wrong"})
        basic = post(web, frames[:1], [1], {"authorization": f"Basic {TOKEN}"})
        info = web.get("/v1/info")
        right = post(web, frames[:2], [1, 2], {"authorization": f"Bearer {TOKEN}"})
        info_ok = web.get("/v1/info", headers={"authorization": f"Bearer {TOKEN}"})
        health = web.get("/healthz")
        scraped = web.get("/metrics")
        schema = web.get("/openapi.json").json()
    for response, detail in ((missing, MISSING), (wrong, WRONG), (basic, MALFORMED)):
        assert response.status_code == 401
        assert response.json() == {"detail": detail}
        assert response.headers["www-authenticate"].startswith("Bearer")
    assert wrong.headers["www-authenticate"] == 'Bearer error="invalid_token"'
    assert info.status_code == 401 and info_ok.status_code == 200
    assert right.status_code == 200
    np.testing.assert_allclose(
        msgpack.unpackb(right.content)["rewards"], direct_rewards(frames[:2], [1, 2]), rtol=1e-6
    )
    assert health.status_code == 200 and scraped.status_code == 200  # open without a token
    counts = {
        s.labels["code"]: s.value
        for f in text_string_to_metric_families(scraped.text)
        if f.name == "tadpole_requests"
        for s in f.samples
        if s.name == "tadpole_requests_total" and s.labels["protocol"] == "http"
    }
    assert counts == {"401": 3.0, "200": 1.0}
    assert schema["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"
    assert "401" in schema["paths"]["/v1/score"]["post"]["responses"]
    assert "security" not in schema["paths"]["/healthz"]["get"]


# --- TLS -----------------------------------------------------------------------------------


def test_grpc_over_tls_with_a_self_signed_certificate(serve, certs, frames):
    server = serve(
        scorer="mock", tls_cert=certs["server"], tls_key=certs["server_key"], token=TOKEN
    )
    with RewardClient(address(server), tls=certs["server"], token=TOKEN, timeout_s=10) as client:
        client.wait_ready(10)
        result = client.score(frames[:4], PROMPT, range(4))
    np.testing.assert_allclose(result.rewards, direct_rewards(frames[:4], range(4)), rtol=1e-6)
    for tls in (False, certs["other"]):  # plaintext, or a CA that did not sign the server's
        with RewardClient(address(server), tls=tls, token=TOKEN, timeout_s=1) as client:
            with pytest.raises(grpc.RpcError) as e:
                client.score(frames[:1], PROMPT, [0])
        assert e.value.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)

    async def tls_async():
        async with AsyncRewardClient(address(server), tls=certs["server"], token=TOKEN) as client:
            return await client.score(frames[:4], PROMPT, range(4))

    np.testing.assert_array_equal(asyncio.run(tls_async()).rewards, result.rewards)


def test_http_over_tls_with_a_self_signed_certificate(serve, http, certs, frames):
    server = serve(scorer="mock")
    url = http(server, token=TOKEN, tls_cert=certs["server"], tls_key=certs["server_key"])
    assert url.startswith("https://")
    trusted = ssl.create_default_context(cafile=certs["server"])
    auth = {"authorization": f"Bearer {TOKEN}"}
    with httpx.Client(base_url=url, verify=trusted, timeout=10) as web:
        response = post(web, frames[:2], [1, 2], auth)
        assert web.get("/healthz").status_code == 200
    assert response.status_code == 200
    np.testing.assert_allclose(
        msgpack.unpackb(response.content)["rewards"], direct_rewards(frames[:2], [1, 2]), rtol=1e-6
    )
    with httpx.Client(base_url=url, timeout=5) as untrusting:  # system roots: not trusted
        with pytest.raises(httpx.ConnectError):
            untrusting.get("/healthz")
    with httpx.Client(base_url=url.replace("https", "http"), timeout=5) as plain:
        with pytest.raises(httpx.HTTPError):
            plain.get("/healthz")


def test_tls_and_token_settings_fail_clearly(certs, tmp_path):
    not_pem = tmp_path / "junk.pem"
    not_pem.write_text("hello")
    cases = {
        "both --tls-cert and --tls-key": dict(tls_cert=certs["server"]),
        "cannot read the TLS key file": dict(tls_cert=certs["server"], tls_key="/nonexistent"),
        "is not PEM": dict(tls_cert=str(not_pem), tls_key=certs["server_key"]),
        "printable ASCII": dict(token="has space"),
    }
    for reason, fields in cases.items():
        with pytest.raises(ValueError, match=reason):
            RewardServer(ServeConfig(port=0, **fields))
    with pytest.raises(ValueError, match="cannot read the TLS CA file"):
        RewardClient("127.0.0.1:1", tls="/nonexistent/ca.pem")
    with pytest.raises(ValueError, match="no PEM certificate"):
        RewardClient("127.0.0.1:1", tls=str(not_pem))
    with pytest.raises(ValueError, match="printable ASCII"):
        RewardClient("127.0.0.1:1", token="two\nlines")
    assert TOKEN not in repr(ServeConfig(token=TOKEN))  # configs get logged; tokens must not


# --- the command line ----------------------------------------------------------------------

TADPOLE = [sys.executable, "-m", "tadpole"]


def start_cli_server(*args: str, env: dict[str, str]) -> tuple[subprocess.Popen, dict[str, str]]:
    """`tadpole serve` in a child process; returns it and its announced gRPC/HTTP addresses."""
    proc = subprocess.Popen(
        [*TADPOLE, "serve", "--scorer", "mock", "--port", "0", "--http-port", "0", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    found: dict[str, str] = {"lines": ""}
    until = time.monotonic() + 60
    assert proc.stdout is not None
    while "SERVING" not in found["lines"]:
        line = proc.stdout.readline()
        if not line or time.monotonic() > until:
            proc.kill()
            raise AssertionError(f"server did not start: {found['lines']}{proc.stdout.read()}")
        found["lines"] += line
        if "listening on" in line:
            found["grpc"] = line.split("listening on ")[1].split(";")[0]
        if "HTTP on" in line:
            found["http"] = line.split("HTTP on ")[1].split(" ")[0]
    return proc, found


@pytest.mark.slow
def test_cli_serve_and_score_with_token_from_env_and_tls(tmp_path, certs):
    image = tmp_path / "frame.png"
    Image.fromarray(np.full((32, 32, 3), 100, np.uint8)).save(image)
    env = {**os.environ, "TADPOLE_TOKEN": TOKEN}
    tls = ["--tls-cert", certs["server"], "--tls-key", certs["server_key"]]
    proc, found = start_cli_server(*tls, env=env)
    try:
        assert "TLS on; scoring needs a bearer token" in found["lines"]
        assert TOKEN not in found["lines"]
        assert found["http"].startswith("https://")

        def score(*args: str, token_env: str | None = None) -> subprocess.Popen:
            child_env = {k: v for k, v in os.environ.items() if k != "TADPOLE_TOKEN"}
            if token_env is not None:
                child_env["TADPOLE_TOKEN"] = token_env
            command = [*TADPOLE, "score", "--prompt", PROMPT, str(image), "--timeout", "20"]
            return subprocess.Popen(
                [*command, "--server", found["grpc"], "--tls-ca", certs["server"], *args],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                env=child_env,
            )

        children = [score("--token", TOKEN), score(token_env=TOKEN), score("--token", "no")]
        by_flag, by_env, wrong = (finished(child) for child in children)  # run side by side
        trusted = ssl.create_default_context(cafile=certs["server"])
        with httpx.Client(base_url=found["http"], verify=trusted, timeout=10) as web:
            frame = np.asarray(Image.open(image).convert("RGB"))[None]
            refused = post(web, frame, [0])
            answered = post(web, frame, [0], {"authorization": f"Bearer {TOKEN}"})
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)
    assert by_flag.returncode == 0, by_flag.stderr
    assert by_env.stdout == by_flag.stdout and "reward=" in by_flag.stdout
    assert wrong.returncode == 1 and "UNAUTHENTICATED: invalid token" in wrong.stderr
    assert refused.status_code == 401 and answered.status_code == 200
    reward = float(by_flag.stdout.split("reward=")[1].split("\t")[0])
    assert msgpack.unpackb(answered.content)["rewards"][0] == pytest.approx(reward, abs=1e-6)


def finished(child: subprocess.Popen, timeout: float = 60) -> subprocess.CompletedProcess:
    """Wait for a child started with piped stdout and stderr."""
    try:
        out, err = child.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        child.kill()
        raise
    return subprocess.CompletedProcess(child.args, child.returncode, out, err)


@pytest.mark.slow
def test_cli_refuses_an_empty_token_and_half_tls(certs):
    env = {k: v for k, v in os.environ.items() if k != "TADPOLE_TOKEN"}
    cases = {
        "the token is empty": ["--token", ""],
        "both --tls-cert and --tls-key": ["--tls-cert", certs["server"]],
    }
    children = {
        reason: subprocess.Popen(
            [*TADPOLE, "serve", "--scorer", "mock", "--port", "0", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        for reason, args in cases.items()
    }
    for reason, child in children.items():
        out = finished(child)
        assert out.returncode == 2 and reason in out.stderr and "Traceback" not in out.stderr


def test_an_actor_reaches_a_tls_reward_server_and_a_tls_learner(serve, certs, frames, tmp_path):
    """`--reward-tls` and `--learner-tls` (a CA file): both of the actor's links verify their
    server and carry the token; an unreadable CA file is one clear error."""
    import random
    import threading

    from tadpole.actor.config import ActorConfig
    from tadpole.actor.learner_link import LearnerLink
    from tadpole.actor.links import ActorError
    from tadpole.actor.reward_link import reward_client
    from tadpole.learner.process import LearnConfig, LearnerServer

    tls = {"tls_cert": certs["server"], "tls_key": certs["server_key"], "token": TOKEN}
    server = serve(scorer="mock", **tls)
    learner = LearnerServer(
        LearnConfig(
            task="cartpole-swingup",
            run_dir=str(tmp_path / "run"),
            port=0,
            preset="cpu-small",
            tensorboard=False,
            train=False,
            **tls,
        )  # fmt: skip
    )
    port = learner.start()
    config = ActorConfig(
        env="cartpole-swingup", reward_server=address(server), learner=f"127.0.0.1:{port}",
        reward_token=TOKEN, learner_token=TOKEN, reward_tls=certs["server"],
        learner_tls=certs["server"],
    )  # fmt: skip
    link = LearnerLink(config, 1, random.Random(0))
    try:
        with reward_client(config) as client:
            result = client.score(frames[:2], PROMPT, [0, 1])
        np.testing.assert_allclose(result.rewards, direct_rewards(frames[:2], [0, 1]), rtol=1e-6)
        assert link.info(threading.Event()).obs_dim == 5  # cartpole's, over TLS with the token
    finally:
        link.close()
        learner.stop()
    for field in ("reward_tls", "learner_tls"):
        bad = ActorConfig(**{**config.__dict__, field: str(tmp_path / "missing-ca.pem")})
        with pytest.raises(ActorError, match="cannot read the TLS CA file"):
            reward_client(bad) if field == "reward_tls" else LearnerLink(bad, 1, random.Random(0))
