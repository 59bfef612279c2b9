"""Golden values and properties of the pure reward math."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tadpole.server.reward import align_rec, combine, symlog, to_epsilon


def test_symlog_golden_values():
    x = torch.tensor([0.0, math.e - 1, -(math.e - 1), 1.0, -3.0])
    expected = torch.tensor([0.0, 1.0, -1.0, math.log(2.0), -math.log(4.0)])
    torch.testing.assert_close(symlog(x), expected)


def test_symlog_is_odd_and_increasing():
    x = torch.linspace(-50, 50, 1001, dtype=torch.float64)
    y = symlog(x)
    torch.testing.assert_close(symlog(-x), -y)
    assert torch.all(y[1:] > y[:-1])


def test_align_rec_golden_values():
    # Two samples of shape (1, 2): hand-computed means.
    noise = torch.tensor([[[0.0, 0.0]], [[1.0, -1.0]]])
    eps_uncond = torch.tensor([[[1.0, 1.0]], [[1.0, 1.0]]])
    eps_cond = torch.tensor([[[0.0, 2.0]], [[1.0, -0.5]]])
    align, rec = align_rec(noise, eps_uncond, eps_cond)
    # sample 0: align = mean((0-1)^2, (2-1)^2) = 1; rec = mean(1,1) - mean(0,4) = 1 - 2 = -1
    # sample 1: align = mean(0, 2.25) = 1.125; rec = mean(0, 4) - mean(0, 0.25) = 2 - 0.125
    torch.testing.assert_close(align, torch.tensor([1.0, 1.125]))
    torch.testing.assert_close(rec, torch.tensor([-1.0, 1.875]))


def test_combine_golden_values():
    align = torch.tensor([0.0, 0.001, 0.01])
    rec = torch.tensor([0.0, -0.01, 0.005])
    expected = torch.tensor(
        [0.0, math.log1p(2.0) - math.log1p(2.0), math.log1p(20.0) + math.log1p(1.0)]
    )
    torch.testing.assert_close(combine(align, rec), expected)
    torch.testing.assert_close(combine(align, rec, w_align=1.0, w_rec=0.0), symlog(align))


def test_means_are_per_sample_over_every_other_dim():
    torch.manual_seed(0)
    noise, eu, ec = (torch.randn(3, 4, 5, 6) for _ in range(3))
    align, rec = align_rec(noise, eu, ec)
    assert align.shape == rec.shape == (3,)
    for i in range(3):  # a batch of one gives the same per-sample terms
        a1, r1 = align_rec(noise[i : i + 1], eu[i : i + 1], ec[i : i + 1])
        torch.testing.assert_close(a1[0], align[i])
        torch.testing.assert_close(r1[0], rec[i])
        torch.testing.assert_close(align[i], ((ec[i] - eu[i]) ** 2).mean())


def test_identical_predictions_give_zero_align_and_rec():
    torch.manual_seed(1)
    noise, eps = torch.randn(2, 4, 8, 8), torch.randn(2, 4, 8, 8)
    align, rec = align_rec(noise, eps, eps.clone())
    assert torch.all(align == 0) and torch.all(rec == 0)
    assert torch.all(combine(align, rec) == 0)


def test_rec_positive_when_text_brings_prediction_closer_to_the_noise():
    torch.manual_seed(2)
    noise = torch.randn(4, 4, 8, 8)
    eps_uncond = noise + 0.5 * torch.randn_like(noise)
    eps_cond = noise + 0.1 * (eps_uncond - noise)
    _, rec = align_rec(noise, eps_uncond, eps_cond)
    assert torch.all(rec > 0)
    _, rec_swapped = align_rec(noise, eps_cond, eps_uncond)
    torch.testing.assert_close(rec_swapped, -rec)


def test_half_precision_inputs_accumulate_in_float32():
    torch.manual_seed(3)
    noise, eu, ec = (torch.randn(2, 4, 16, 16) for _ in range(3))
    a32, r32 = align_rec(noise, eu, ec)
    a16, r16 = align_rec(noise.half(), eu.half(), ec.half())
    assert a16.dtype == torch.float32
    torch.testing.assert_close(a16, a32, atol=1e-3, rtol=1e-3)
    torch.testing.assert_close(r16, r32, atol=2e-3, rtol=1e-2)


def test_shape_mismatch_is_a_clear_error():
    with pytest.raises(ValueError, match="shapes differ"):
        align_rec(torch.zeros(2, 4), torch.zeros(2, 4), torch.zeros(3, 4))


@pytest.mark.parametrize("prediction_type", ["epsilon", "v_prediction", "sample"])
def test_to_epsilon_recovers_the_true_noise(prediction_type):
    torch.manual_seed(4)
    x0, eps = torch.randn(3, 4, 8, 8), torch.randn(3, 4, 8, 8)
    a = torch.tensor([0.9, 0.5, 0.1])
    ab = a.reshape(3, 1, 1, 1)
    x_t = ab.sqrt() * x0 + (1 - ab).sqrt() * eps
    output = {
        "epsilon": eps,
        "v_prediction": ab.sqrt() * eps - (1 - ab).sqrt() * x0,
        "sample": x0,
    }[prediction_type]
    torch.testing.assert_close(to_epsilon(output, x_t, a, prediction_type), eps)


def test_to_epsilon_rejects_unknown_type():
    with pytest.raises(ValueError, match="prediction_type"):
        to_epsilon(torch.zeros(1, 1), torch.zeros(1, 1), torch.ones(1), "flow")  # type: ignore[arg-type]


# --- normalisations (the paper's appendix, "Normalization Study") ---------------------------


def test_each_pointwise_normalization_equals_its_formula():
    from tadpole.server.reward import normalize_term, symexp, variant_reward

    align = torch.tensor([0.001, -0.0004, 0.0, 0.002], dtype=torch.float64)
    rec = torch.tensor([0.005, -0.01, 0.002, 0.0], dtype=torch.float64)
    neg = torch.tensor([0.001, 0.003, -0.002, 0.0], dtype=torch.float64)
    x, y = 2000.0 * align, 200.0 * rec
    formulas = {
        "symlog": lambda v: torch.sign(v) * torch.log(1 + torch.abs(v)),
        "direct": lambda v: v,
        "symexp": lambda v: torch.sign(v) * (torch.exp(torch.abs(v)) - 1),
    }
    for name, f in formulas.items():
        torch.testing.assert_close(normalize_term(x, name), f(x))
        torch.testing.assert_close(combine(align, rec, normalization=name), f(x) + f(y))
        torch.testing.assert_close(variant_reward("rec", align, rec, normalization=name), f(y))
        torch.testing.assert_close(
            variant_reward("contrastive", align, rec, neg, normalization=name),
            f(200.0 * (rec - neg)),
        )
    torch.testing.assert_close(combine(align, rec), combine(align, rec, normalization="symlog"))
    torch.testing.assert_close(symlog(symexp(x)), x)  # symexp inverts symlog
    with pytest.raises(ValueError, match="minmax and standardize need running statistics"):
        normalize_term(x, "minmax")


def test_minmax_and_standardize_equal_their_formulas_on_running_statistics():
    from tadpole.common.normalization import RewardStats, minmax_rescale, standardize

    rng = np.random.default_rng(0)
    chunks = [rng.normal(3.0, 2.0, n) for n in (7, 1, 30, 12)]
    stats = RewardStats()
    for c in chunks:
        stats.update(c)
    seen = np.concatenate(chunks)
    assert stats.count == seen.size
    np.testing.assert_allclose([stats.mean, stats.std], [seen.mean(), seen.std()], rtol=1e-12)
    assert (stats.low, stats.high) == (seen.min(), seen.max())
    x = np.array([seen.min(), seen.max(), 0.5, 10.0])
    lo, hi = seen.min(), seen.max()
    np.testing.assert_allclose(stats.apply(x, "minmax"), 2 * (x - lo) / (hi - lo) - 1)
    np.testing.assert_allclose(stats.apply(x, "minmax")[:2], [-1.0, 1.0])
    np.testing.assert_allclose(stats.apply(x, "standardize"), (x - seen.mean()) / seen.std())
    np.testing.assert_allclose(minmax_rescale(x, 0.0, 10.0), x / 5 - 1)
    np.testing.assert_allclose(standardize(x, 1.0, 2.0), (x - 1) / 2)
    np.testing.assert_array_equal(minmax_rescale(x, 1.0, 1.0), np.zeros(4))  # one value seen
    restored = RewardStats.from_state(stats.state())  # what a checkpoint holds
    assert restored == stats
    with pytest.raises(ValueError, match="minmax or standardize"):
        stats.apply(x, "symlog")
