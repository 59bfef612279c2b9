"""The `tadpole` command as a user runs it: real processes, real sockets."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

TADPOLE = [sys.executable, "-m", "tadpole"]


def run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*TADPOLE, *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def images(tmp_path) -> list[str]:
    rng = np.random.default_rng(0)
    paths = []
    for i, size in enumerate([(120, 160), (480, 480)]):
        path = tmp_path / f"frame{i}.png"
        Image.fromarray(rng.integers(0, 256, (*size, 3), dtype=np.uint8)).save(path)
        paths.append(str(path))
    return paths


def start_server(tmp_path: Path, *args: str) -> tuple[subprocess.Popen, int]:
    port_file = tmp_path / "port"
    proc = subprocess.Popen(
        [*TADPOLE, "serve", "--port", "0", "--port-file", str(port_file), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    until = time.monotonic() + 60
    while not port_file.exists():
        if proc.poll() is not None or time.monotonic() > until:
            proc.kill()
            raise AssertionError(f"server did not start: {proc.stdout.read()}")
        time.sleep(0.05)
    return proc, int(port_file.read_text())


def test_make_tiny_model_then_score_in_process(tmp_path, images):
    out = run("make-tiny-model", str(tmp_path / "tiny"))
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "tiny" / "model_index.json").exists()
    scored = run(
        "score", "--prompt", "a person standing", *images, "--model", str(tmp_path / "tiny")
    )
    assert scored.returncode == 0, scored.stderr
    lines = scored.stdout.strip().splitlines()
    assert [line.split("\t")[0] for line in lines] == images
    assert all(line.split("\t")[1].startswith("reward=") for line in lines)


def test_serve_and_score_over_the_wire_agree_with_in_process(tmp_path, images, tiny_model):
    proc, port = start_server(tmp_path, "--scorer", "diffusion", "--model", tiny_model)
    try:
        remote = run("score", "--prompt", "a dog", *images, "--server", f"127.0.0.1:{port}")
        assert remote.returncode == 0, remote.stderr
        local = run("score", "--prompt", "a dog", *images, "--model", tiny_model)
        assert local.returncode == 0, local.stderr
        rewards = [
            [float(line.split("\t")[1].removeprefix("reward=")) for line in out.splitlines()]
            for out in (remote.stdout, local.stdout)
        ]
        np.testing.assert_allclose(rewards[0], rewards[1], atol=1e-5)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0
    assert "SERVING diffusion scorer" in out and "shutting down" in out


def test_serve_with_a_missing_model_exits_with_a_clear_error(tmp_path):
    env = {**os.environ, "HF_HUB_CACHE": str(tmp_path / "empty-cache")}
    proc = subprocess.run(
        [*TADPOLE, "serve", "--port", "0", "--scorer", "diffusion", "--model", "org/absent"],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    assert proc.returncode == 2
    assert "org/absent" in proc.stderr and "hf download" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_score_needs_exactly_one_backend(images):
    out = run("score", "--prompt", "x", *images)
    assert out.returncode == 2 and "exactly one of" in out.stderr


def test_score_takes_a_reward_variant_and_refuses_contrastive_without_a_negative(tmp_path, capsys):
    import numpy as np
    from PIL import Image

    from tadpole.cli import main

    path = tmp_path / "frame.png"
    Image.fromarray(np.full((32, 32, 3), 90, np.uint8)).save(path)
    base = [str(path), "--prompt", "a pole pointing up", "--scorer", "mock"]
    assert main(["score", *base, "--variant", "contrastive"]) == 2
    assert "needs a negative_prompt" in capsys.readouterr().err
    assert main(["score", *base, "--variant", "contrastive", "--negative-prompt", "down"]) == 0
    contrastive = capsys.readouterr().out
    assert main(["score", *base]) == 0
    paper = capsys.readouterr().out
    assert contrastive.startswith(str(path)) and contrastive != paper
