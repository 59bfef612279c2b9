"""Explain: the denoised predictions a reward compares, from the scorers, over gRPC and HTTP
(same validation, batcher and limits as scoring), and `tadpole explain`'s PNG strips."""

from __future__ import annotations

import base64
import subprocess
import sys

import grpc
import httpx
import numpy as np
import pytest
import torch
from PIL import Image

from tadpole.client import RewardClient
from tadpole.protos import reward_pb2
from tadpole.server.explain import MAX_EXPLAIN_CELLS, decode_explanation, predicted_x0
from tadpole.server.mock import MockScorer
from tadpole.server.scorer import ScoreJob

TOY = "tadpole/models/toy-cartpole"


def test_predicted_x0_inverts_the_forward_noising():
    gen = torch.Generator().manual_seed(0)
    x0, eps = torch.randn(3, 4, 8, 8, generator=gen), torch.randn(3, 4, 8, 8, generator=gen)
    a = torch.tensor([0.9, 0.5, 0.1])
    x_t = a.sqrt().reshape(-1, 1, 1, 1) * x0 + (1 - a).sqrt().reshape(-1, 1, 1, 1) * eps
    torch.testing.assert_close(predicted_x0(x_t, eps, a), x0, rtol=1e-5, atol=1e-5)


@pytest.fixture(params=["mock", "tiny", "toy"])
def scorer(request, tiny_scorer):
    if request.param == "mock":
        return MockScorer()
    if request.param == "tiny":
        return tiny_scorer
    from tadpole.server.diffusion import DiffusionScorer

    return DiffusionScorer(TOY, device="cpu")


def test_an_explained_frame_scores_as_it_does_unexplained(scorer, frames):
    seeds = np.arange(3, dtype=np.uint64)
    plain = ScoreJob(frames[:3], "a pole pointing up", seeds, noise_range=(300, 301))
    asked = ScoreJob(frames[:3], "a pole pointing up", seeds, noise_range=(300, 301), explain=True)
    other = ScoreJob(frames[3:5], "something else", seeds[:2])
    want = scorer.score([plain])[0]
    got, beside = scorer.score([asked, other])
    np.testing.assert_array_equal(got.reward, want.reward)
    assert beside.explanation is None and want.explanation is None
    e = got.explanation
    r = scorer.info.resolution
    for image in (e.noised, e.cond, e.uncond):
        assert image.shape == (3, r, r, 3) and image.dtype == np.uint8
    assert e.difference.shape == (3, r, r) and e.difference.dtype == np.float32
    assert 0 <= e.difference.min() and e.difference.max() <= 1
    # the map is |cond - uncond| of the decoded predictions, up to their uint8 rounding
    approx = np.abs(e.cond.astype(float) - e.uncond.astype(float)).mean(-1) / 255
    np.testing.assert_allclose(e.difference, approx, atol=2.5 / 255)
    assert e.synthetic == isinstance(scorer, MockScorer)
    alone = scorer.score([ScoreJob(frames[1:2], "a pole pointing up", seeds[1:2],
                                   noise_range=(300, 301), explain=True)])[0]  # fmt: skip
    np.testing.assert_array_equal(alone.explanation.cond[0], e.cond[1])


def test_an_explained_job_is_one_draw_of_single_frames(frames):
    with pytest.raises(ValueError, match="one draw"):
        ScoreJob(frames[:2], "p", np.zeros(2, np.uint64), noise_samples=2, explain=True)


def _request(frames, levels=(200, 500), **kw):
    return reward_pb2.ExplainRequest(
        prompt=kw.pop("prompt", "a pole pointing up"),
        frames=frames.tobytes(),
        shape=list(frames.shape),
        seeds=list(range(len(frames))),
        noise_levels=list(levels),
        **kw,
    )


def test_explain_over_grpc_through_the_scoring_batcher(serve, frames):
    server = serve(scorer="mock")
    with RewardClient(f"127.0.0.1:{server.port}") as client:
        before = server.core.batcher.stats.items
        r = client.stub.Explain(_request(frames[:2]), timeout=30)
        assert server.core.batcher.stats.items - before == 4  # 2 frames x 2 levels, queued
        assert r.synthetic and "synthetic" in r.note and r.resolution == 64
        assert [(e.frame, e.noise_level) for e in r.explanations] == [
            (0, 200), (0, 500), (1, 200), (1, 500)
        ]  # fmt: skip
        # each cell's reward is Score's for that frame, seed and t
        for e in r.explanations:
            frame = frames[e.frame : e.frame + 1]
            t = e.noise_level
            s = client.score(frame, "a pole pointing up", [e.seed], noise_range=(t, t + 1))
            assert np.float32(e.reward) == s.rewards[0]
        arrays = decode_explanation(r.explanations[0], r.resolution)
        assert arrays["cond"].shape == (64, 64, 3) and arrays["difference"].shape == (64, 64)
        drawn = client.stub.Explain(_request(frames[:1], levels=()), timeout=30)
        assert 400 <= drawn.explanations[0].noise_level < 500  # the server's default range


@pytest.mark.parametrize(
    "overrides, levels, n, match",
    [
        ({}, range(MAX_EXPLAIN_CELLS + 1), 1, "the limit is 16"),
        ({}, (1000,), 1, "not in"),
        ({}, (5, 5), 1, "repeat"),
        ({"max_message_mb": 0.3}, range(0, 800, 100), 1, "message"),  # 8 x 53 KB answer
        ({"max_request_frames": 2}, (100,), 3, "frames"),
    ],
)
def test_bad_explain_requests_are_invalid_argument(serve, frames, overrides, levels, n, match):
    server = serve(scorer="mock", **overrides)
    with RewardClient(f"127.0.0.1:{server.port}") as client:
        request = _request(frames[:n], levels=levels)
        with pytest.raises(grpc.RpcError) as e:
            client.stub.Explain(request, timeout=30)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert match in e.value.details()


def test_params_that_explain_does_not_use_are_refused(serve, frames):
    server = serve(scorer="mock")
    with RewardClient(f"127.0.0.1:{server.port}") as client:
        ranged = reward_pb2.RewardParams(noise_range=reward_pb2.NoiseRange(low=1, high=2))
        for params, match in [
            (ranged, "noise_levels"),
            (reward_pb2.RewardParams(noise_samples=4), "noise_samples"),
        ]:
            with pytest.raises(grpc.RpcError) as e:
                client.stub.Explain(_request(frames[:1], params=params), timeout=30)
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert match in e.value.details()


def test_the_clip_scorer_cannot_explain_on_either_protocol(serve, frames, tmp_path):
    from tadpole.server.clip import make_tiny_clip
    from tadpole.server.http import HttpServer, create_app

    server = serve(scorer="clip", clip_model=str(make_tiny_clip(tmp_path / "clip")), device="cpu")
    with RewardClient(f"127.0.0.1:{server.port}") as client:
        with pytest.raises(grpc.RpcError) as e:
            client.stub.Explain(_request(frames[:1]), timeout=30)
        assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert "clip scorer cannot explain" in e.value.details()
    with HttpServer(create_app(lambda: server.core)) as http:
        r = httpx.post(f"http://127.0.0.1:{http.port}/v1/explain", json=_json(frames[:1]))
        assert r.status_code == 422 and "cannot explain" in r.json()["detail"]


def _json(frames, levels=(200, 500), **kw):
    return {
        "prompt": "a pole pointing up",
        "frames": base64.b64encode(frames.tobytes()).decode(),
        "shape": list(frames.shape),
        "seeds": [str(i) for i in range(len(frames))],
        "noise_levels": list(levels),
        **kw,
    }


def test_explain_over_http_gives_the_grpc_answer(serve, frames):
    from tadpole.server.http import HttpServer, create_app

    server = serve(scorer="mock", max_message_mb=1.0)
    with RewardClient(f"127.0.0.1:{server.port}") as client:
        want = client.stub.Explain(_request(frames[:2]), timeout=30)
    with HttpServer(create_app(lambda: server.core)) as http:
        url = f"http://127.0.0.1:{http.port}/v1/explain"
        r = httpx.post(url, json=_json(frames[:2]), timeout=30)
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["synthetic"] is True and len(body["explanations"]) == 4
        for got, e in zip(body["explanations"], want.explanations, strict=True):
            assert base64.b64decode(got["cond"]) == e.cond
            assert base64.b64decode(got["difference"]) == e.difference
            assert np.float32(got["reward"]) == np.float32(e.reward)
        too_many = httpx.post(url, json=_json(frames[:1], levels=range(17)), timeout=30)
        assert too_many.status_code == 422 and "limit is 16" in too_many.json()["detail"]
        bogus = httpx.post(url, json={"prompt": "p", "bogus": 1}, timeout=30)
        assert bogus.status_code == 422 and "ExplainRequest" in bogus.json()["detail"]
        wrong_type = httpx.post(url, content=b"x", headers={"content-type": "text/plain"})
        assert wrong_type.status_code == 415
        huge = httpx.post(url, json=_json(np.zeros((1, 512, 512, 3), np.uint8)), timeout=30)
        assert huge.status_code == 413  # over the 1 MiB message limit: not read whole


def _png(tmp_path, name="frame.png"):
    x = np.zeros((96, 96, 3), np.uint8)
    x[20:80, 40:56] = (200, 60, 60)
    Image.fromarray(x).save(tmp_path / name)
    return tmp_path / name


def _explain_cli(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "tadpole", "explain", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


@pytest.mark.timeout(900)  # three processes that import torch, on a loaded machine
def test_the_cli_writes_one_strip_per_noise_level_in_process_and_from_a_server(serve, tmp_path):
    import os

    png = _png(tmp_path)
    root = os.getcwd()
    local = _explain_cli(str(png), "--prompt", "a pole", "--scorer", "mock", "--noise-levels",
                         "200", "500", "--out", str(tmp_path / "local"), cwd=root)  # fmt: skip
    assert local.returncode == 0, local.stderr
    assert "synthetic" in local.stdout
    strips = sorted((tmp_path / "local").glob("*.png"))
    assert [p.name for p in strips] == ["frame-t200.png", "frame-t500.png"]
    with Image.open(strips[0]) as im:
        assert im.size[0] == 5 * 64  # input, noised, cond, uncond, difference
    server = serve(scorer="mock")
    remote = _explain_cli(str(png), "--prompt", "a pole", "--server", f"127.0.0.1:{server.port}",
                          "--noise-levels", "200", "500", "--out", str(tmp_path / "remote"),
                          cwd=root)  # fmt: skip
    assert remote.returncode == 0, remote.stderr
    assert remote.stdout.replace("remote", "local") == local.stdout  # same seeds, same mock
    bad = _explain_cli(str(png), "--prompt", "a pole", "--scorer", "mock", "--noise-levels",
                       "5000", cwd=root)  # fmt: skip
    assert bad.returncode == 1 and bad.stderr.strip().count("\n") == 0
    assert "noise level 5000" in bad.stderr


def test_explain_cells_queue_like_scores_and_a_full_queue_refuses_the_request(serve, frames):
    from test_server_limits import GatedScorer, wait_until

    scorer = GatedScorer()
    server = serve(scorer_factory=lambda: scorer, max_batch=8, max_delay_ms=0, max_queue=2)
    with RewardClient(f"127.0.0.1:{server.port}") as client:
        one = reward_pb2.ScoreRequest(prompt="p", frames=frames[:1].tobytes(), shape=[1, 64, 64, 3])
        running = client.stub.Score.future(one, timeout=120)
        assert scorer.entered.wait(60)  # the model is busy with it
        with pytest.raises(grpc.RpcError) as e:  # 3 cells, room for 2: refused whole
            client.stub.Explain(_request(frames[:1], levels=(100, 200, 300)), timeout=60)
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "queue full" in e.value.details()
        scorer.gate.set()
        assert len(running.result().rewards) == 1
        wait_until(lambda: server.core.batcher.depth == 0, "the cancelled cells are dropped")
        r = client.stub.Explain(_request(frames[:1], levels=(100, 200)), timeout=60)
        assert [e.noise_level for e in r.explanations] == [100, 200]


def test_an_explain_request_over_the_message_limit_is_refused_by_grpc(serve, frames):
    server = serve(scorer="mock", max_message_mb=0.01)  # 10485 bytes; one frame is 12288
    with RewardClient(f"127.0.0.1:{server.port}") as client:
        with pytest.raises(grpc.RpcError) as e:
            client.stub.Explain(_request(frames[:1]), timeout=30)
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED


@pytest.mark.timeout(900)  # two processes that load a model, on a loaded machine
@pytest.mark.parametrize("model", ["toy", "tiny"])
def test_the_cli_explains_a_real_model_in_process(model, tiny_model, tmp_path):
    """`tadpole explain --model DIR`: the toy model and a (tiny random) SD folder, not
    synthetic, one strip per level at the model's resolution, each strip's cond and uncond
    panels different pictures (the prompt changed the prediction)."""
    import os

    folder = TOY if model == "toy" else tiny_model
    done = _explain_cli(str(_png(tmp_path)), "--prompt", "a pole pointing up", "--model", folder,
                        "--device", "cpu", "--noise-levels", "300", "600", "--out",
                        str(tmp_path / "out"), cwd=os.getcwd())  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "synthetic" not in done.stdout and "SYNTHETIC" not in done.stdout
    lines = done.stdout.strip().splitlines()
    assert [line.split("\t")[1] for line in lines] == ["t=300", "t=600"]
    from tadpole.server.diffusion import DiffusionScorer

    r = DiffusionScorer(folder, device="cpu").info.resolution
    for name in ("frame-t300.png", "frame-t600.png"):
        with Image.open(tmp_path / "out" / name) as im:
            assert im.size == (5 * r, r + 14)  # one label band: not synthetic
            panels = np.asarray(im.convert("RGB"))[14:].astype(float)
        cond, uncond = panels[:, 2 * r : 3 * r], panels[:, 3 * r : 4 * r]
        assert np.abs(cond - uncond).max() > 0  # the text conditioning changed the prediction
