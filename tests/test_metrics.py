"""Prometheus metrics for both protocols: gRPC Score, the video stream and ScoreClip record into
the one registry, scraped from `--metrics-port` or from the HTTP app's `/metrics`."""

from __future__ import annotations

import re
import subprocess
import sys
import urllib.request

import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from tadpole.client import RewardClient
from tadpole.server.metrics import Metrics, MetricsServer
from tadpole.server.service import RewardServer, ServeConfig

PROMPT = "a dog walking"


def scrape(url: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    """GET a /metrics page: {(sample name, sorted labels): value}."""
    with urllib.request.urlopen(url, timeout=10) as response:
        assert response.status == 200
        text = response.read().decode()
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def requests(page: dict, protocol: str, code: str = "OK") -> float:
    return page.get(("tadpole_requests_total", (("code", code), ("protocol", protocol))), 0.0)


def frames_scored(page: dict, protocol: str) -> float:
    return page.get(("tadpole_frames_scored_total", (("protocol", protocol),)), 0.0)


def exercise(address: str, url: str) -> None:
    """Score, stream an episode and score a clip, scraping before and after each."""
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (3, 32, 32, 3), dtype=np.uint8)
    episode = rng.integers(0, 256, (6, 32, 32, 3), dtype=np.uint8)
    with RewardClient(address, timeout_s=30) as client:
        client.wait_ready(60)
        before = scrape(url)
        assert requests(before, "grpc") == 0 and requests(before, "grpc-video") == 0

        client.score(frames, PROMPT)
        after_score = scrape(url)
        assert requests(after_score, "grpc") == 1
        assert frames_scored(after_score, "grpc") == 3
        assert requests(after_score, "grpc-video") == 0

        with client.video_session(PROMPT, 4, 2, episode_length=6, seed=3) as session:
            for frame in episode:
                session.send(frame)
            session.end()
        after_stream = scrape(url)  # recorded before the client saw the stream's end
        assert requests(after_stream, "grpc-video") == 1
        assert frames_scored(after_stream, "grpc-video") == 6
        assert requests(after_stream, "grpc") == 1
        count = ("tadpole_request_seconds_count", (("protocol", "grpc-video"),))
        assert after_stream[count] == 1

        with pytest.raises(Exception, match="window n must be in"):
            client.score_clip(episode, PROMPT, 0, 1)
        client.score_clip(episode, PROMPT, 4, 1, seed=1)
        after_clip = scrape(url)
        assert requests(after_clip, "grpc-clip") == 1
        assert requests(after_clip, "grpc-clip", "INVALID_ARGUMENT") == 1
        assert frames_scored(after_clip, "grpc-clip") == 6


def test_grpc_and_video_counters_on_a_metrics_port():
    """In process, no HTTP app: RewardServer + MetricsServer on port 0 (real sockets)."""
    metrics = Metrics()
    config = ServeConfig(port=0, warmup=False, video_scorer="mock")
    server = RewardServer(config, metrics=metrics)
    port = server.start()
    exporter = MetricsServer(metrics, "127.0.0.1", 0)
    exporter.start()
    try:
        assert re.fullmatch(r"http://127\.0\.0\.1:\d+/metrics", exporter.url)
        exporter_port = int(exporter.url.rsplit(":", 1)[1].split("/")[0])
        assert exporter_port != 0
        exercise(f"127.0.0.1:{port}", exporter.url)
    finally:
        exporter.stop()
        server.stop(0)


def test_metrics_port_in_use_is_an_os_error():
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        with pytest.raises(OSError):
            MetricsServer(Metrics(), "127.0.0.1", taken.getsockname()[1]).start()


def test_unauthenticated_video_calls_are_counted():
    from tadpole.protos import video_pb2, video_pb2_grpc

    metrics = Metrics()
    token = "s3cret-token-for-metrics"
    config = ServeConfig(port=0, warmup=False, video_scorer="mock", token=token)
    server = RewardServer(config, metrics=metrics)
    port = server.start()
    try:
        server.wait_ready(60)
        import grpc

        with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
            stub = video_pb2_grpc.VideoRewardServiceStub(channel)
            with pytest.raises(grpc.RpcError) as e:
                stub.ScoreClip(video_pb2.ScoreClipRequest(prompt=PROMPT), timeout=10)
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
        page = {
            (s.name, tuple(sorted(s.labels.items()))): s.value
            for family in text_string_to_metric_families(metrics.render().decode())
            for s in family.samples
        }
        assert requests(page, "grpc-clip", "UNAUTHENTICATED") == 1
    finally:
        server.stop(0)


def test_a_stream_the_client_cancels_is_counted_once_as_cancelled():
    import threading

    metrics = Metrics()
    server = RewardServer(ServeConfig(port=0, warmup=False, video_scorer="mock"), metrics=metrics)
    port = server.start()
    recorded = threading.Event()
    observe = metrics.observe_request

    def spy(protocol: str, status: str, seconds: float, frames: int) -> None:
        observe(protocol, status, seconds, frames)  # the real recorder, then a gate for the test
        if protocol == "grpc-video":
            recorded.set()

    metrics.observe_request = spy  # type: ignore[method-assign]
    frame = np.zeros((32, 32, 3), np.uint8)
    try:
        with RewardClient(f"127.0.0.1:{port}", timeout_s=30) as client:
            client.wait_ready(60)
            session = client.video_session(PROMPT, 4, 1, seed=0)
            session.send(frame, wait=True)
            session.send(frame, wait=True)
            session.close()  # mid-episode: cancels the stream
            assert recorded.wait(60)
        page = {
            (s.name, tuple(sorted(s.labels.items()))): s.value
            for family in text_string_to_metric_families(metrics.render().decode())
            for s in family.samples
        }
        assert requests(page, "grpc-video", "CANCELLED") == 1
        assert requests(page, "grpc-video") == 0
        assert frames_scored(page, "grpc-video") == 2
    finally:
        server.stop(0)


# --- the command line: real `tadpole serve` processes ------------------------------------------


def start_serve(*flags: str) -> tuple[subprocess.Popen, str]:
    """`tadpole serve` (mock image and video scorers) on port 0; it and its output to SERVING."""
    command = [sys.executable, "-m", "tadpole", "serve", "--scorer", "mock"]
    proc = subprocess.Popen(
        [*command, "--video-scorer", "mock", "--port", "0", *flags],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines = ""
    assert proc.stdout is not None
    while lines.count("SERVING") < 2:  # the image scorer, then the video scorer
        line = proc.stdout.readline()
        if not line:
            proc.wait()
            raise AssertionError(f"tadpole serve ended before SERVING:\n{lines}")
        lines += line
    return proc, lines


def stop_serve(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@pytest.mark.parametrize("flags", [["--metrics-port", "0"], ["--http-port", "0"]])
def test_cli_serve_exposes_grpc_and_video_metrics(flags):
    proc, lines = start_serve(*flags)
    try:
        grpc_address = re.search(r"listening on (\S+);", lines)
        url = re.search(r"Prometheus metrics at (http://\S+/metrics)", lines)
        assert grpc_address and url, lines
        if flags[0] == "--http-port":  # /metrics of the HTTP app, the port it announced
            http = re.search(r"HTTP on (http://\S+)", lines)
            assert http and url.group(1) == f"{http.group(1)}/metrics", lines
        exercise(grpc_address.group(1), url.group(1))
    finally:
        stop_serve(proc)


def test_cli_serve_says_when_metrics_are_off():
    proc, lines = start_serve()
    try:
        assert "Prometheus metrics off (set --metrics-port" in lines, lines
    finally:
        stop_serve(proc)


def test_cli_serve_refuses_a_taken_metrics_port():
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = str(taken.getsockname()[1])
        run = subprocess.run(
            [sys.executable, "-m", "tadpole", "serve", "--port", "0", "--metrics-port", port],
            capture_output=True,
            text=True,
        )
    assert run.returncode == 2, run.stdout + run.stderr
    assert f"tadpole serve: metrics port {port}: " in run.stderr
    assert "Traceback" not in run.stderr


def _score(client, frames, bad):
    from tadpole.protos import reward_pb2

    if bad:
        return client.stub.Score(reward_pb2.ScoreRequest(prompt=PROMPT, frames=b"xx", shape=[1]))
    return client.score(frames, PROMPT)


def _explain(client, frames, bad):
    from tadpole.protos import reward_pb2

    request = reward_pb2.ExplainRequest(
        prompt=PROMPT,
        frames=frames.tobytes(),
        shape=[1] if bad else list(frames.shape),
        seeds=list(range(len(frames))),
        noise_levels=[200, 500],
    )
    return client.stub.Explain(request)


def _clip(client, frames, bad):
    return client.score_clip(frames, PROMPT, 0 if bad else 2, 1, seed=1)


@pytest.mark.parametrize(
    ("method", "protocol"),
    [(_score, "grpc"), (_explain, "grpc-explain"), (_clip, "grpc-clip")],
    ids=["Score", "Explain", "ScoreClip"],
)
def test_every_unary_grpc_method_is_counted_once_with_its_status_and_frames(method, protocol):
    """Score, Explain and ScoreClip share one recorder (`observe_unary`): an answered call is
    one OK with its frames, a refused one is one INVALID_ARGUMENT with none."""
    import grpc

    metrics = Metrics()
    server = RewardServer(ServeConfig(port=0, warmup=False, video_scorer="mock"), metrics=metrics)
    port = server.start()
    exporter = MetricsServer(metrics, "127.0.0.1", 0)
    exporter.start()
    frames = np.random.default_rng(0).integers(0, 256, (3, 32, 32, 3), dtype=np.uint8)
    try:
        with RewardClient(f"127.0.0.1:{port}", timeout_s=30) as client:
            client.wait_ready(60)
            method(client, frames, bad=False)
            page = scrape(exporter.url)
            assert requests(page, protocol) == 1
            assert frames_scored(page, protocol) == 3
            count = ("tadpole_request_seconds_count", (("protocol", protocol),))
            assert page[count] == 1
            with pytest.raises(Exception) as refused:
                method(client, frames, bad=True)
            if isinstance(refused.value, grpc.RpcError):
                assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            page = scrape(exporter.url)
            assert requests(page, protocol, "INVALID_ARGUMENT") == 1
            assert requests(page, protocol) == 1 and frames_scored(page, protocol) == 3
            others = {"grpc", "grpc-explain", "grpc-clip"} - {protocol}
            assert all(requests(page, p) == 0 for p in others)
    finally:
        exporter.stop()
        server.stop(0)
