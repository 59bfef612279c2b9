"""Reward variants: the pure math, the scorers against it, validation, gRPC and HTTP alike."""

from __future__ import annotations

import base64
import math

import grpc
import httpx
import numpy as np
import pytest
import torch

from tadpole.protos import reward_pb2, reward_pb2_grpc
from tadpole.server.http import HttpServer, create_app
from tadpole.server.mock import MockScorer
from tadpole.server.requests import Defaults, InvalidRequest, Limits, parse_score_request
from tadpole.server.reward import (
    VARIANTS,
    align_rec,
    combine,
    symlog,
    variant_reward,
)
from tadpole.server.scorer import ScoreJob

PROMPT, NEGATIVE = "a person standing", "a person lying down"


def job(frames, seeds, prompt=PROMPT, **kw) -> ScoreJob:
    return ScoreJob(frames, prompt, np.asarray(seeds, dtype=np.uint64), **kw)


# --- the pure math -------------------------------------------------------------------------


def test_variant_golden_values():
    align = torch.tensor([0.001, 0.0])
    rec = torch.tensor([0.005, -0.01])
    rec_neg = torch.tensor([-0.005, -0.01])
    torch.testing.assert_close(variant_reward("paper", align, rec), combine(align, rec))
    expected_rec = torch.tensor([math.log1p(1.0), -math.log1p(2.0)])
    torch.testing.assert_close(variant_reward("rec", align, rec), expected_rec)
    # rec - rec_neg = [0.01, 0]: symlog(200 * 0.01) = log(3), symlog(0) = 0
    expected_contrast = torch.tensor([math.log1p(2.0), 0.0])
    torch.testing.assert_close(
        variant_reward("contrastive", align, rec, rec_neg), expected_contrast
    )
    torch.testing.assert_close(
        variant_reward("rec", align, rec, w_rec=1.0, w_align=0.0), symlog(rec)
    )


def test_variants_need_what_they_read():
    z = torch.zeros(2)
    with pytest.raises(ValueError, match="rec_negative"):
        variant_reward("contrastive", z, z)
    with pytest.raises(ValueError, match="unknown reward variant"):
        variant_reward("clip", z, z)  # type: ignore[arg-type]


def test_contrastive_and_rec_are_signed_by_alignment():
    """Higher means the prompt explains the noisy frame better (than nothing / the negative)."""
    torch.manual_seed(0)
    noise = torch.randn(4, 4, 8, 8)
    eps_uncond = noise + 0.5 * torch.randn_like(noise)
    close = noise + 0.1 * torch.randn_like(noise)  # the prompt that fits
    far = noise + 0.4 * torch.randn_like(noise)  # the prompt that does not
    align, rec_close = align_rec(noise, eps_uncond, close)
    _, rec_far = align_rec(noise, eps_uncond, far)
    assert torch.all(
        variant_reward("rec", align, rec_close) > variant_reward("rec", align, rec_far)
    )
    assert torch.all(variant_reward("contrastive", align, rec_close, rec_far) > 0)
    assert torch.all(variant_reward("contrastive", align, rec_far, rec_close) < 0)


# --- scorers against the math --------------------------------------------------------------


def _spy(scorer, monkeypatch) -> list:
    """Record every (eps, eps_uncond, eps_cond, eps_neg) the scorer computes."""
    import tadpole.server.diffusion as diffusion

    calls: list = []
    original = scorer.predict_noise
    real_draws = diffusion.draw_batch_noise

    def draws(*args, **kw):
        out = real_draws(*args, **kw)
        calls.append({"eps": out[1]})
        return out

    def predict(x_t, t, cond, negative=None):
        out = original(x_t, t, cond, negative)
        calls[-1].update(uncond=out[0], cond=out[1], neg=out[2], index=negative)
        return out

    monkeypatch.setattr(diffusion, "draw_batch_noise", draws)
    monkeypatch.setattr(scorer, "predict_noise", predict)
    return calls


def test_each_variant_matches_the_pure_math_on_the_scorers_predictions(
    tiny_scorer, frames, monkeypatch
):
    """A mixed batch (every variant, K = 2, other weights): rewards = the math on the eps."""
    calls = _spy(tiny_scorer, monkeypatch)
    jobs = [
        job(frames[:2], [1, 2], variant="paper"),
        job(frames[2:4], [3, 4], variant="contrastive", negative_prompt=NEGATIVE, noise_samples=2),
        job(frames[4:6], [5, 6], variant="rec", w_rec=50.0),
        job(frames[6:8], [7, 8], variant="contrastive", negative_prompt="a red car", w_rec=10.0),
    ]
    terms = tiny_scorer.score(jobs)
    (c,) = calls
    align, rec = align_rec(c["eps"], c["uncond"], c["cond"])  # (M,)
    index = c["index"][0]
    assert index.tolist() == [2, 3, 4, 5, 8, 9]  # frame-major draws of the contrastive jobs
    _, rec_neg_sub = align_rec(c["eps"][index], c["uncond"][index], c["neg"])
    rec_neg = torch.zeros_like(rec)
    rec_neg[index] = rec_neg_sub
    spans = [(0, 2, 1), (2, 6, 2), (6, 8, 1), (8, 10, 1)]
    for j, t, (start, stop, k) in zip(jobs, terms, spans, strict=True):
        a = align[start:stop].reshape(-1, k).mean(1)
        r = rec[start:stop].reshape(-1, k).mean(1)
        n = rec_neg[start:stop].reshape(-1, k).mean(1)
        expected = variant_reward(j.variant, a, r, n, w_align=j.w_align, w_rec=j.w_rec)
        np.testing.assert_allclose(t.reward, expected.numpy(), rtol=1e-5, atol=1e-6)
        assert (t.rec_negative is not None) == j.contrastive
        if j.contrastive:
            np.testing.assert_allclose(t.rec_negative, n.numpy(), rtol=1e-5, atol=1e-8)


def test_contrastive_batch_invariance_on_the_tiny_model(tiny_scorer, frames):
    """The negative branch keeps per-frame exactness: alone == inside a mixed batch."""
    contrastive = job(frames[:3], [11, 12, 13], variant="contrastive", negative_prompt=NEGATIVE)
    together = tiny_scorer.score([job(frames[3:], range(5)), contrastive])[1]
    alone = tiny_scorer.score([contrastive])[0]
    for i in range(3):
        one = tiny_scorer.score(
            [job(frames[i : i + 1], [11 + i], variant="contrastive", negative_prompt=NEGATIVE)]
        )[0]
        np.testing.assert_allclose(one.reward, alone.reward[i : i + 1], atol=1e-5, rtol=0)
    np.testing.assert_allclose(together.reward, alone.reward, atol=1e-5, rtol=0)
    np.testing.assert_allclose(together.rec_negative, alone.rec_negative, atol=1e-7, rtol=1e-5)


@pytest.mark.parametrize("scorer_name", ["mock", "tiny"])
def test_negative_equal_to_prompt_gives_zero_contrast(scorer_name, tiny_scorer, frames):
    scorer = MockScorer() if scorer_name == "mock" else tiny_scorer
    t = scorer.score([job(frames[:4], range(4), variant="contrastive", negative_prompt=PROMPT)])[0]
    np.testing.assert_allclose(t.rec, t.rec_negative, atol=1e-6)
    np.testing.assert_allclose(t.reward, 0.0, atol=1e-3)


def test_mock_variants_follow_the_math(frames):
    mock = MockScorer()
    paper = mock.score([job(frames, range(8))])[0]
    rec = mock.score([job(frames, range(8), variant="rec")])[0]
    con = mock.score([job(frames, range(8), variant="contrastive", negative_prompt=NEGATIVE)])[0]
    np.testing.assert_array_equal(paper.rec, rec.rec)
    np.testing.assert_allclose(rec.reward, symlog(200.0 * torch.from_numpy(rec.rec)), rtol=1e-6)
    np.testing.assert_array_equal(con.rec, paper.rec)  # same seeds, same prompt branch
    expected = symlog(200.0 * (torch.from_numpy(con.rec) - torch.from_numpy(con.rec_negative)))
    np.testing.assert_allclose(con.reward, expected, rtol=1e-5, atol=1e-6)
    assert paper.rec_negative is None and not np.allclose(con.rec, con.rec_negative)


# --- validation ----------------------------------------------------------------------------


def test_score_job_refuses_inconsistent_variants(frames):
    with pytest.raises(ValueError, match="needs a negative_prompt"):
        job(frames[:1], [0], variant="contrastive")
    with pytest.raises(ValueError, match="only used by the contrastive"):
        job(frames[:1], [0], negative_prompt=NEGATIVE)
    with pytest.raises(ValueError, match="unknown reward variant"):
        job(frames[:1], [0], variant="clip")  # type: ignore[arg-type]


def _parse(frames, defaults: Defaults | None = None, **kw):
    values = dict(
        prompt=PROMPT,
        frames=frames.tobytes(),
        shape=list(frames.shape),
        seeds=[],
        noise_range=None,
        w_align=None,
        w_rec=None,
        noise_samples=0,
    )
    values.update(kw)
    return parse_score_request(
        **values, limits=Limits(), defaults=defaults or Defaults(), num_train_timesteps=1000
    )


def test_parse_chooses_the_variant_and_validates_the_negative_prompt(frames):
    assert _parse(frames[:1]).variant == "paper"
    assert _parse(frames[:1], variant="").variant == "paper"
    assert _parse(frames[:1], defaults=Defaults(variant="rec")).variant == "rec"
    j = _parse(frames[:1], variant="contrastive", negative_prompt=NEGATIVE)
    assert (j.variant, j.negative_prompt) == ("contrastive", NEGATIVE)
    cases = {
        "variant must be one of paper, rec, contrastive": {"variant": "clip"},
        "the contrastive variant needs a negative_prompt": {"variant": "contrastive"},
        "negative_prompt is only used by the contrastive variant": {"negative_prompt": "x"},
        "negative_prompt is empty": {"variant": "contrastive", "negative_prompt": "   "},
        "negative_prompt has 513 characters": {
            "variant": "contrastive",
            "negative_prompt": "x" * 513,
        },
    }
    for message, kw in cases.items():
        with pytest.raises(InvalidRequest, match=message):
            _parse(frames[:1], **kw)
    with pytest.raises(InvalidRequest, match="needs a negative_prompt"):
        _parse(frames[:1], defaults=Defaults(variant="contrastive"))


# --- over the wire -------------------------------------------------------------------------


def _grpc(server, frames, **kw) -> reward_pb2.ScoreResponse:
    stub = reward_pb2_grpc.RewardServiceStub(grpc.insecure_channel(f"127.0.0.1:{server.port}"))
    request = reward_pb2.ScoreRequest(
        prompt=PROMPT, frames=frames.tobytes(), shape=list(frames.shape), **kw
    )
    return stub.Score(request, timeout=10)


def test_variants_over_grpc_and_http_give_the_same_numbers(serve, frames):
    server = serve(scorer="mock")
    http = HttpServer(create_app(lambda: server.core), "127.0.0.1", 0)
    port = http.start()
    mock = MockScorer()
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:
            for variant in VARIANTS:
                extra = {"negative_prompt": NEGATIVE} if variant == "contrastive" else {}
                seeds = list(range(20, 28))
                over_grpc = _grpc(server, frames, seeds=seeds, variant=variant, **extra)
                body = {
                    "prompt": PROMPT,
                    "frames": base64.b64encode(frames.tobytes()).decode(),
                    "shape": list(frames.shape),
                    "seeds": seeds,
                    "variant": variant,
                    **extra,
                }
                over_http = client.post("/v1/score", json=body)
                assert over_http.status_code == 200, over_http.text
                direct = mock.score([job(frames, seeds, variant=variant, **extra)])[0]
                np.testing.assert_allclose(over_grpc.rewards, direct.reward, rtol=1e-6)
                np.testing.assert_allclose(over_http.json()["rewards"], direct.reward, rtol=1e-6)
                expected_neg = [] if direct.rec_negative is None else direct.rec_negative
                np.testing.assert_allclose(over_grpc.rec_negative, expected_neg, rtol=1e-6)
                np.testing.assert_allclose(
                    over_http.json()["rec_negative"], expected_neg, rtol=1e-6
                )
            missing = client.post(
                "/v1/score",
                json={
                    "prompt": PROMPT,
                    "frames": base64.b64encode(frames[:1].tobytes()).decode(),
                    "shape": [1, 64, 64, 3],
                    "variant": "contrastive",
                },
            )
            assert missing.status_code == 422
            assert missing.json() == {"detail": "the contrastive variant needs a negative_prompt"}
    finally:
        http.stop()
    with pytest.raises(grpc.RpcError) as e:
        _grpc(server, frames[:1], variant="contrastive")
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert e.value.details() == "the contrastive variant needs a negative_prompt"


def test_server_default_variant_is_reported_and_applied(serve, frames):
    server = serve(scorer="mock", variant="rec")
    stub = reward_pb2_grpc.RewardServiceStub(grpc.insecure_channel(f"127.0.0.1:{server.port}"))
    assert stub.GetInfo(reward_pb2.GetInfoRequest(), timeout=5).variant == "rec"
    default = _grpc(server, frames[:2], seeds=[1, 2])
    explicit = _grpc(server, frames[:2], seeds=[1, 2], variant="rec")
    paper = _grpc(server, frames[:2], seeds=[1, 2], variant="paper")
    np.testing.assert_array_equal(default.rewards, explicit.rewards)
    assert not np.allclose(default.rewards, paper.rewards)
    contrastive_server = serve(scorer="mock", variant="contrastive")
    with pytest.raises(grpc.RpcError, match="needs a negative_prompt"):
        _grpc(contrastive_server, frames[:1])
    ok = _grpc(contrastive_server, frames[:1], seeds=[3], negative_prompt=NEGATIVE)
    assert len(ok.rec_negative) == 1


def test_explicit_zero_weight_in_params_is_honoured_over_grpc_and_http(serve, frames):
    """params.w_align = 0 gives the rec-only reward symlog(w_rec rec); only unset is default."""
    server = serve(scorer="mock")
    http = HttpServer(create_app(lambda: server.core), "127.0.0.1", 0)
    port = http.start()
    seeds = list(range(30, 38))
    direct = MockScorer().score([job(frames, seeds)])[0]
    rec_only = symlog(200.0 * torch.from_numpy(direct.rec)).numpy()
    default = direct.reward
    assert not np.allclose(rec_only, default)
    try:
        zero = _grpc(server, frames, seeds=seeds, params=reward_pb2.RewardParams(w_align=0.0))
        np.testing.assert_allclose(zero.rewards, rec_only, rtol=1e-5, atol=1e-6)
        unset = _grpc(server, frames, seeds=seeds, params=reward_pb2.RewardParams())
        np.testing.assert_allclose(unset.rewards, default, rtol=1e-6)
        older = _grpc(server, frames, seeds=seeds, w_align=0.0)
        np.testing.assert_allclose(older.rewards, rec_only, rtol=1e-5, atol=1e-6)
        body = {
            "prompt": PROMPT,
            "frames": base64.b64encode(frames.tobytes()).decode(),
            "shape": list(frames.shape),
            "seeds": seeds,
        }
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:
            zero_http = client.post("/v1/score", json={**body, "params": {"w_align": 0}})
            assert zero_http.status_code == 200, zero_http.text
            np.testing.assert_allclose(zero_http.json()["rewards"], rec_only, rtol=1e-5, atol=1e-6)
            unset_http = client.post("/v1/score", json={**body, "params": {}})
            np.testing.assert_allclose(unset_http.json()["rewards"], default, rtol=1e-6)
            both = client.post("/v1/score", json={**body, "w_align": 0, "params": {"w_align": 0}})
            assert both.status_code == 422
            assert both.json() == {"detail": "w_align is set both in params and in the older field"}
    finally:
        http.stop()


@pytest.mark.parametrize("normalization", ["symlog", "direct", "symexp"])
def test_normalization_param_gives_its_formula_over_grpc_and_http(serve, frames, normalization):
    """RewardParams.normalization picks f in f(w1 align) + f(w2 rec); unset is symlog."""
    from tadpole.server.reward import normalize_term

    server = serve(scorer="mock")
    http = HttpServer(create_app(lambda: server.core), "127.0.0.1", 0)
    port = http.start()
    seeds = list(range(40, 48))
    direct = MockScorer().score([job(frames, seeds)])[0]
    a, r = torch.from_numpy(direct.align).double(), torch.from_numpy(direct.rec).double()
    f = {  # the formulas, written out
        "symlog": lambda v: torch.sign(v) * torch.log1p(v.abs()),
        "direct": lambda v: v,
        "symexp": lambda v: torch.sign(v) * torch.expm1(v.abs()),
    }[normalization]
    expected = (f(2000.0 * a) + f(200.0 * r)).numpy()
    torch.testing.assert_close(normalize_term(2000.0 * a, normalization), f(2000.0 * a))
    try:
        params = reward_pb2.RewardParams(normalization=normalization)
        over_grpc = _grpc(server, frames, seeds=seeds, params=params)
        np.testing.assert_allclose(over_grpc.rewards, expected, rtol=1e-4, atol=1e-5)
        body = {
            "prompt": PROMPT,
            "frames": base64.b64encode(frames.tobytes()).decode(),
            "shape": list(frames.shape),
            "seeds": seeds,
            "params": {"normalization": normalization},
        }
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:
            over_http = client.post("/v1/score", json=body)
            assert over_http.status_code == 200, over_http.text
            np.testing.assert_allclose(over_http.json()["rewards"], expected, rtol=1e-4, atol=1e-5)
            refused = client.post("/v1/score", json={**body, "params": {"normalization": "minmax"}})
            assert refused.status_code == 422
            assert "needs running statistics" in refused.json()["detail"]
    finally:
        http.stop()
    unset = _grpc(server, frames, seeds=seeds)
    np.testing.assert_allclose(unset.rewards, direct.reward, rtol=1e-6)  # symlog by default
    with pytest.raises(grpc.RpcError, match="normalization must be one of symlog, direct, symexp"):
        _grpc(server, frames, seeds=seeds, params=reward_pb2.RewardParams(normalization="log"))


def test_server_default_normalization_is_applied_to_requests_that_name_none(serve, frames):
    server = serve(scorer="mock", normalization="direct")
    seeds = list(range(8))
    terms = MockScorer().score([job(frames, seeds)])[0]
    expected = 2000.0 * terms.align.astype(np.float64) + 200.0 * terms.rec
    np.testing.assert_allclose(_grpc(server, frames, seeds=seeds).rewards, expected, rtol=1e-4)
    named = _grpc(
        server, frames, seeds=seeds, params=reward_pb2.RewardParams(normalization="symlog")
    )
    np.testing.assert_allclose(named.rewards, terms.reward, rtol=1e-6)
