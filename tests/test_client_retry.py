"""RewardClient retries a paper-sized request (480x480x3 x 8 frames, 5.5 MB) when the server
dies under it and comes back: gRPC retries only calls whose request fits its per-call retry
buffer, 256 KiB by default (issue #14: a 288 KB request failed with UNAVAILABLE).

Two real server processes on one port: the first takes the call into its model and is
SIGKILLed there; the second, started after, answers the retried call."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading

import grpc
import numpy as np
import pytest

from tadpole.client import DeadlineExceeded, RewardClient

SERVER = """
import sys, threading
from tadpole.server.mock import MockScorer
from tadpole.server.service import RewardServer, ServeConfig

class Hang(MockScorer):
    def score(self, jobs):
        print("IN_MODEL", flush=True)
        threading.Event().wait()

port, mode = int(sys.argv[1]), sys.argv[2]
server = RewardServer(
    ServeConfig(port=port, warmup=False), (lambda: Hang()) if mode == "hang" else None
)
server.start()
server.wait_ready(120)
print("READY", flush=True)
threading.Event().wait()
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(port: int, mode: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", SERVER, str(port), mode], stdout=subprocess.PIPE, text=True
    )


def wait_line(proc: subprocess.Popen, line: str) -> None:
    assert proc.stdout is not None
    for got in proc.stdout:  # blocks until the child prints it (or exits: then it fails)
        if got.strip() == line:
            return
    raise AssertionError(f"the server exited (code {proc.wait()}) before printing {line}")


def test_a_paper_sized_request_is_retried_across_a_server_restart():
    port = free_port()
    frames = np.random.default_rng(0).integers(0, 256, (8, 480, 480, 3), dtype=np.uint8)
    assert frames.nbytes > 5_000_000
    first = start(port, "hang")
    second = None
    try:
        wait_line(first, "READY")
        outcome: dict = {}
        with RewardClient(f"127.0.0.1:{port}", timeout_s=600) as client:

            def call() -> None:
                try:
                    outcome["result"] = client.score(frames, "a person standing", seeds=range(8))
                except Exception as e:  # reported by the assertion below
                    outcome["error"] = e

            caller = threading.Thread(target=call)
            caller.start()
            wait_line(first, "IN_MODEL")  # the 5.5 MB request is in the first server's model
            first.kill()
            first.wait()
            second = start(port, "serve")
            caller.join(600)
        assert "error" not in outcome, f"not retried: {outcome.get('error')!r}"
        assert outcome["result"].rewards.shape == (8,)
        assert outcome["result"].seeds.tolist() == list(range(8))
    finally:
        for proc in (first, second):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()


def test_a_deadline_error_says_how_much_work_it_was_and_what_to_raise(serve):
    """#17.4: the default 30 s deadline is shorter than one real Score call on a CPU; the
    error must say what to raise."""
    from test_server_limits import GatedScorer

    scorer = GatedScorer()
    server = serve(scorer_factory=lambda: scorer)
    frames = np.zeros((3, 8, 8, 3), np.uint8)
    with RewardClient(f"127.0.0.1:{server.port}", timeout_s=0.5) as client:
        client.info(timeout_s=60)  # the limits, fetched before the clock matters
        try:
            with pytest.raises(DeadlineExceeded) as e:
                client.score(frames, "a person standing", noise_samples=2)
        finally:
            scorer.gate.set()
    assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert "0.5 s for 3 frame(s) x 2 noise draws" in e.value.details()
    assert "timeout_s=" in str(e.value)
