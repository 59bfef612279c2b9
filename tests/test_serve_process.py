"""`tadpole serve` as a real process: shutdown whatever clients did, one-line start-up refusals
(issue #14)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from tadpole.protos import video_pb2

TADPOLE = [sys.executable, "-m", "tadpole"]


def clean_env() -> dict[str, str]:
    drop = {"TADPOLE_TOKEN", "TADPOLE_ALLOW_NO_TOKEN"}
    return {k: v for k, v in os.environ.items() if k not in drop}


def test_sigterm_ends_the_server_within_its_grace_after_garbage_on_video_streams(tmp_path):
    """Before: after two unparseable ScoreVideo messages, SIGTERM hung in 6 of 6 runs (once
    for over 4 minutes): grpcio's stop(grace).wait() never returned."""
    port_file = tmp_path / "port"
    server = subprocess.Popen(
        [*TADPOLE, "serve", "--scorer", "mock", "--video-scorer", "mock", "--port", "0"]
        + ["--port-file", str(port_file), "--no-warmup"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=clean_env(),
    )
    release = threading.Event()
    try:
        assert server.stdout is not None
        for line in server.stdout:  # blocks until the banner (or exit: then it fails)
            if "SERVING" in line:
                break
        else:
            raise AssertionError(f"the server exited with {server.wait()} before SERVING")
        port = int(port_file.read_text())
        channel = grpc.insecure_channel(f"127.0.0.1:{port}")
        raw = channel.stream_stream(
            "/tadpole.v1.VideoRewardService/ScoreVideo",
            response_deserializer=video_pb2.VideoResponse.FromString,
        )

        def garbage_then_silence():
            yield b"\xff"
            yield b"\x0a\xff\xff"
            release.wait(300)

        def silence():
            release.wait(300)
            yield from ()

        calls = [raw(garbage_then_silence(), timeout=300) for _ in range(2)]
        calls += [raw(silence(), timeout=300) for _ in range(2)]
        health = health_pb2_grpc.HealthStub(channel)
        status = health.Check(health_pb2.HealthCheckRequest(service=""), timeout=60)
        assert status.status == health_pb2.HealthCheckResponse.SERVING
        started = time.monotonic()
        server.send_signal(signal.SIGTERM)
        code = server.wait(timeout=120)  # only detects the hang; the README has the figure
        took = time.monotonic() - started
        print(f"shutdown after stream garbage took {took:.2f} s")
        assert code == 0
        rest = server.stdout.read()
        assert "shutting down" in rest and "Traceback" not in rest
    finally:
        release.set()
        if server.poll() is None:
            server.kill()
            server.wait()


def test_no_token_beyond_loopback_and_a_taken_port_are_refused_in_one_line():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        runs = {
            "open": [*TADPOLE, "serve", "--scorer", "mock", "--host", "0.0.0.0", "--port", "0"],
            "taken": [*TADPOLE, "serve", "--scorer", "mock", "--port", str(port)],
        }
        children = {
            name: subprocess.Popen(
                argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=clean_env()
            )
            for name, argv in runs.items()
        }
        out = {name: child.communicate(timeout=300) for name, child in children.items()}
    assert children["open"].returncode == 2
    assert "refusing to listen on 0.0.0.0 without a token" in out["open"][1]
    assert "--insecure-no-token" in out["open"][1]
    assert children["taken"].returncode == 2
    assert f"port {port} is in use" in out["taken"][1]
    for _, stderr in out.values():
        assert "Traceback" not in stderr and len(stderr.strip().splitlines()) == 1


def test_a_missing_model_is_refused_before_listening(tmp_path):
    """Before: `serve` printed "listening on ..." and then refused (issue 27)."""
    missing = tmp_path / "no-such-model"
    out = subprocess.run(
        [*TADPOLE, "serve", "--scorer", "diffusion", "--model", str(missing), "--device", "cpu"]
        + ["--port", "0"],
        capture_output=True,
        text=True,
        env=clean_env(),
        timeout=300,
    )
    assert out.returncode == 2, out.stderr
    assert "listening on" not in out.stdout
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "does not exist" in lines[0] and "Traceback" not in lines[0]


def test_sigterm_while_the_model_loads_ends_serve(tmp_path):
    """Before: serve ignored Ctrl-C and SIGTERM until its model had loaded. The model folder's
    tadpole.json is a FIFO nobody writes, so loading blocks for as long as the test likes."""
    model = tmp_path / "model"
    model.mkdir()
    os.mkfifo(model / "tadpole.json")
    port_file = tmp_path / "port"
    server = subprocess.Popen(
        [*TADPOLE, "serve", "--scorer", "diffusion", "--model", str(model), "--device", "cpu"]
        + ["--port", "0"]
        + ["--port-file", str(port_file)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=clean_env(),
    )
    try:
        assert server.stdout is not None
        for line in server.stdout:  # blocks until the port file is written (or exit: fails)
            if "Prometheus metrics" in line:
                break
        else:
            raise AssertionError(f"the server exited with {server.wait()} before listening")
        with grpc.insecure_channel(f"127.0.0.1:{int(port_file.read_text())}") as channel:
            status = health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(service=""), timeout=60
            )
        assert status.status == health_pb2.HealthCheckResponse.NOT_SERVING  # still loading
        server.send_signal(signal.SIGTERM)
        code = server.wait(timeout=120)
        rest = server.stdout.read()
    finally:
        if server.poll() is None:
            server.kill()
            server.wait()
    assert code == 0 and "shutting down" in rest and "Traceback" not in rest
