"""Real weights and GPUs: skipped unless the local Hugging Face cache / a CUDA device has them."""

from __future__ import annotations

import numpy as np
import pytest

from tadpole.server.models import ModelNotFoundError, resolve_model_dir
from tadpole.server.scorer import ScoreJob

SD21_BASE = "stabilityai/stable-diffusion-2-1-base"


def _cached(model: str) -> bool:
    try:
        resolve_model_dir(model)
        return True
    except ModelNotFoundError:
        return False


@pytest.mark.weights
@pytest.mark.skipif(not _cached(SD21_BASE), reason=f"{SD21_BASE} is not in the local HF cache")
def test_sd21_base_scores_and_is_batch_invariant():
    from tadpole.server.diffusion import DiffusionScorer

    scorer = DiffusionScorer(SD21_BASE)
    assert scorer.resolution == 512 and scorer.info.prediction_type == "epsilon"
    frames = np.random.default_rng(0).integers(0, 256, (4, 480, 480, 3), dtype=np.uint8)
    seeds = np.arange(4, dtype=np.uint64)
    batched = scorer.score([ScoreJob(frames, "a person standing", seeds)])[0]
    single = scorer.score([ScoreJob(frames[:1], "a person standing", seeds[:1])])[0]
    tol = 1e-5 if scorer.device.type == "cpu" else 2e-2  # half precision on a GPU
    np.testing.assert_allclose(single.reward, batched.reward[:1], atol=tol)


@pytest.mark.gpu
def test_tiny_model_on_gpu_matches_cpu_within_half_precision(tiny_model, frames):
    torch = pytest.importorskip("torch")
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    from tadpole.server.diffusion import DiffusionScorer

    seeds = np.arange(8, dtype=np.uint64)
    job = ScoreJob(frames, "a person standing", seeds)
    cpu = DiffusionScorer(tiny_model, device="cpu").score([job])[0]
    gpu = DiffusionScorer(tiny_model, device="cuda", dtype="float16").score([job])[0]
    np.testing.assert_allclose(gpu.align, cpu.align, rtol=5e-2, atol=1e-4)
    single = DiffusionScorer(tiny_model, device="cuda", dtype="float16").score(
        [ScoreJob(frames[:1], "a person standing", seeds[:1])]
    )[0]
    np.testing.assert_allclose(single.reward, gpu.reward[:1], atol=2e-2)
