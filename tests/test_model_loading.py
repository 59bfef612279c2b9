"""Loading real-world model folders: fp16-variant snapshots, dtype and device checks, prompts
longer than the text encoder takes."""

from __future__ import annotations

import re
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch

from tadpole.server.models import (
    ModelNotFoundError,
    check_device_dtype,
    weights_variant,
)
from tadpole.server.scorer import ScoreJob


@pytest.fixture(scope="module")
def fp16_model(tmp_path_factory) -> str:
    """The tiny model (seed 0) saved as SD downloads often are: only *.fp16.safetensors."""
    from tadpole.server.tiny import make_tiny_model

    return str(make_tiny_model(tmp_path_factory.mktemp("models") / "fp16", variant="fp16"))


def test_fp16_snapshot_holds_only_variant_files_and_is_detected(fp16_model):
    from pathlib import Path

    for part in ("unet", "vae", "text_encoder"):
        files = [f.name for f in (Path(fp16_model) / part).iterdir() if "safetensors" in f.name]
        assert files and all(".fp16." in f for f in files), files
        assert weights_variant(Path(fp16_model) / part) == "fp16"
        assert weights_variant(Path(fp16_model) / part, "fp16") == "fp16"
        with pytest.raises(ModelNotFoundError, match="no plain weight files"):
            weights_variant(Path(fp16_model) / part, "default")


def test_plain_snapshot_loads_plain_and_refuses_fp16(tiny_model):
    from pathlib import Path

    assert weights_variant(Path(tiny_model) / "unet") is None
    with pytest.raises(ModelNotFoundError, match="no fp16-variant weight files"):
        weights_variant(Path(tiny_model) / "unet", "fp16")
    with pytest.raises(ValueError, match="weights variant must be one of"):
        weights_variant(Path(tiny_model) / "unet", "fp8")  # type: ignore[arg-type]


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_fp16_snapshot_scores_upcast_to_the_asked_dtype(fp16_model, tiny_model, frames, dtype):
    from tadpole.server.diffusion import DiffusionScorer

    scorer = DiffusionScorer(fp16_model, device="cpu", dtype=dtype)
    want = getattr(torch, dtype)
    assert scorer.info.dtype == dtype
    assert {p.dtype for p in scorer.unet.parameters()} == {want}
    assert {p.dtype for p in scorer.vae.parameters()} == {want}
    # The same seed-0 weights as the plain tiny model, rounded once to fp16, then upcast.
    plain = DiffusionScorer(tiny_model, device="cpu", dtype="float32")
    torch.testing.assert_close(
        scorer.unet.conv_in.weight,
        plain.unet.conv_in.weight.to(torch.float16).to(want),
        atol=0,
        rtol=0,
    )
    seeds = np.arange(2, dtype=np.uint64)
    terms = scorer.score([ScoreJob(frames[:2], "a person standing", seeds)])[0]
    reference = plain.score([ScoreJob(frames[:2], "a person standing", seeds)])[0]
    assert np.isfinite(terms.reward).all()
    tol = 1e-2 if dtype == "float32" else 0.3  # fp16-rounded weights; bf16 arithmetic
    np.testing.assert_allclose(terms.reward, reference.reward, atol=tol, rtol=tol)


def test_float16_on_cpu_and_bad_devices_are_refused_with_one_clear_reason():
    assert check_device_dtype("cpu", "auto") == (torch.device("cpu"), torch.float32)
    assert check_device_dtype("cpu", "bfloat16")[1] == torch.bfloat16
    with pytest.raises(ValueError, match="float16 on the CPU is not supported"):
        check_device_dtype("cpu", "float16")
    with pytest.raises(ValueError, match="dtype must be one of"):
        check_device_dtype("cpu", "float8")
    with pytest.raises(ValueError, match="is not a device"):
        check_device_dtype("gpu0", "auto")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device here"):
            check_device_dtype("cuda", "auto")


def test_prompt_longer_than_the_text_encoder_is_refused_with_its_token_count(tiny_scorer):
    fits = "a person standing"
    tiny_scorer.check_prompt(fits)
    long = "a person standing up straight on green grass under a blue sky " * 2  # byte tokens
    with pytest.raises(ValueError, match=r"prompt is \d+ tokens long; the text encoder takes 77"):
        tiny_scorer.check_prompt(long)
    with pytest.raises(ValueError, match="tokens long"):  # never cut silently when scoring
        tiny_scorer.score([ScoreJob(np.zeros((1, 64, 64, 3), np.uint8), long, np.zeros(1))])


def test_server_refuses_a_long_prompt_before_batching_it(tiny_scorer):
    from tadpole.server.requests import InvalidRequest
    from tadpole.server.service import ScoringCore, ServeConfig

    core = ScoringCore(tiny_scorer, ServeConfig(scorer="diffusion", warmup=False))
    frame = np.zeros((1, 64, 64, 3), np.uint8)
    values = dict(
        frames=frame.tobytes(),
        shape=frame.shape,
        seeds=[0],
        noise_range=None,
        w_align=None,
        w_rec=None,
        noise_samples=0,
    )
    try:
        assert core.parse(prompt="a person standing", **values).prompt == "a person standing"
        with pytest.raises(InvalidRequest, match=r"prompt is \d+ tokens long"):
            core.parse(prompt="a person standing " * 6, **values)
        with pytest.raises(InvalidRequest, match=r"prompt is \d+ tokens long"):
            core.parse(
                prompt="a",
                variant="contrastive",
                negative_prompt="a person standing " * 6,
                **values,
            )
    finally:
        core.close()


# The command line: real processes.

TADPOLE = [sys.executable, "-m", "tadpole"]


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*TADPOLE, *args], capture_output=True, text=True, timeout=600)


@pytest.fixture
def image(tmp_path) -> str:
    from PIL import Image

    path = tmp_path / "frame.png"
    frame = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    Image.fromarray(frame).save(path)
    return str(path)


def _reward(stdout: str) -> float:
    return float(stdout.split("\t")[1].removeprefix("reward="))


def test_score_dtype_reproduces_a_bfloat16_server_and_the_banner_names_every_model(
    tmp_path, tiny_model, image
):
    port_file = tmp_path / "port"
    proc = subprocess.Popen(
        [
            *TADPOLE,
            "serve",
            "--port",
            "0",
            "--port-file",
            str(port_file),
            "--scorer",
            "diffusion",
            "--model",
            tiny_model,
            "--device",
            "cpu",
            "--dtype",
            "bfloat16",
            "--video-scorer",
            "mock",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert proc.stdout is not None
        banner = []
        for line in proc.stdout:  # ordered by the server's own lines, no sleeps
            banner.append(line)
            if "max batch" in line:
                break
        serving = [line for line in banner if "SERVING" in line]
        assert len(serving) == 2, banner
        assert (
            f"diffusion scorer {tiny_model} on cpu (bfloat16, 64px, epsilon, batch-invariant on)"
            in serving[0]
        )  # on by default on the CPU, and the banner says so
        assert "video" in serving[1] and "px" in serving[1]
        port = int(port_file.read_text())
        remote = _run("score", "--prompt", "a dog", image, "--server", f"127.0.0.1:{port}")
        assert remote.returncode == 0, remote.stderr
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=60)
    bf16 = _run("score", "--prompt", "a dog", image, "--model", tiny_model, "--dtype", "bfloat16")
    fp32 = _run("score", "--prompt", "a dog", image, "--model", tiny_model)
    assert bf16.returncode == 0 and fp32.returncode == 0, bf16.stderr + fp32.stderr
    assert _reward(bf16.stdout) == _reward(remote.stdout)  # bitwise: same model, dtype, seed
    assert _reward(fp32.stdout) != _reward(remote.stdout)  # --dtype is really used


def test_score_loads_an_fp16_snapshot(fp16_model, image):
    out = _run("score", "--prompt", "a dog", image, "--model", fp16_model, "--dtype", "float32")
    assert out.returncode == 0, out.stderr
    assert np.isfinite(_reward(out.stdout))
    forced = _run("score", "--prompt", "a dog", image, "--model", fp16_model)
    assert _reward(forced.stdout) == _reward(out.stdout)
    refused = _run(
        "score", "--prompt", "a", image, "--model", fp16_model, "--weights-variant", "default"
    )
    assert refused.returncode == 2 and "no plain weight files" in refused.stderr
    assert "Traceback" not in refused.stderr


def test_float16_on_cpu_is_refused_before_the_port_is_bound_once_with_exit_2(tiny_model, image):
    serve = _run(
        "serve", "--port", "0", "--scorer", "diffusion", "--model", tiny_model,
        "--device", "cpu", "--dtype", "float16",
    )  # fmt: skip
    assert serve.returncode == 2
    assert "listening" not in serve.stdout
    assert serve.stderr.count("float16 on the CPU is not supported") == 1, serve.stderr
    score = _run(
        "score", "--prompt", "a", image, "--model", tiny_model, "--device", "cpu",
        "--dtype", "float16",
    )  # fmt: skip
    assert score.returncode == 2 and "Traceback" not in score.stderr
    assert score.stderr.count("float16 on the CPU is not supported") == 1, score.stderr


def test_score_refuses_a_prompt_longer_than_the_text_encoder(tiny_model, image):
    out = _run("score", "--prompt", "a person standing " * 6, image, "--model", tiny_model)
    assert out.returncode == 2
    assert re.search(r"prompt is \d+ tokens long; the text encoder takes 77", out.stderr)


def test_make_tiny_model_writes_an_fp16_only_snapshot(tmp_path):
    from pathlib import Path

    out = _run("make-tiny-model", str(tmp_path / "m"), "--fp16")
    assert out.returncode == 0, out.stderr
    assert "fp16-variant files only" in out.stdout
    for part in ("unet", "vae", "text_encoder"):
        assert weights_variant(Path(tmp_path / "m" / part)) == "fp16"


@pytest.mark.parametrize("setting, on", [("auto", True), ("on", True), ("off", False)])
def test_serve_batch_invariant_setting_reaches_the_scorer(tiny_model, setting, on):
    """`tadpole serve --batch-invariant`: auto is on on the CPU; off trades it for speed."""
    from tadpole.server.service import ServeConfig, build_scorer

    config = ServeConfig(
        scorer="diffusion", model=tiny_model, device="cpu", batch_invariant=setting
    )
    assert build_scorer(config).batch_invariant is on
