"""The diffusion scorer on the tiny offline model, and the mock scorer."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tadpole.server.diffusion import DiffusionScorer
from tadpole.server.mock import MockScorer
from tadpole.server.model_parts import frames_to_pixels
from tadpole.server.models import ModelNotFoundError
from tadpole.server.scorer import ScoreJob, draw_frame_noise

PROMPT = "a person standing"


def job(frames, seeds, prompt=PROMPT, **kw) -> ScoreJob:
    return ScoreJob(frames, prompt, np.asarray(seeds, dtype=np.uint64), **kw)


def test_tiny_model_loads_through_the_real_path(tiny_scorer):
    info = tiny_scorer.info
    assert (info.kind, info.device, info.dtype) == ("diffusion", "cpu", "float32")
    assert info.resolution == 64 and info.prediction_type == "epsilon"
    assert not any(p.requires_grad for p in tiny_scorer.unet.parameters())


def test_pixels_are_normalised_to_minus_one_one():
    """The authors feed 2*pixels-1 on 0..255 values; we divide by 255 first."""
    frames = np.zeros((2, 64, 64, 3), np.uint8)
    frames[1] = 255
    x = frames_to_pixels(frames, 64, torch.device("cpu"), torch.float32)
    assert x.shape == (2, 3, 64, 64) and x.is_contiguous()
    assert torch.all(x[0] == -1.0) and torch.all(x[1] == 1.0)


def test_frames_of_any_size_are_resized():
    frames = np.random.default_rng(0).integers(0, 256, (2, 120, 90, 3), dtype=np.uint8)
    x = frames_to_pixels(frames, 64, torch.device("cpu"), torch.float32)
    assert x.shape == (2, 3, 64, 64)
    assert float(x.min()) >= -1.0 and float(x.max()) <= 1.0


def test_batch_invariance_one_request_of_n_equals_n_requests_of_one(tiny_scorer, frames):
    """The authors' repeat_interleave/chunk batching is only right for one frame; ours isn't."""
    seeds = np.arange(100, 108)
    batched = tiny_scorer.score([job(frames, seeds)])[0]
    for i in range(len(frames)):
        single = tiny_scorer.score([job(frames[i : i + 1], seeds[i : i + 1])])[0]
        np.testing.assert_allclose(single.reward, batched.reward[i : i + 1], atol=1e-5, rtol=0)
        np.testing.assert_allclose(single.align, batched.align[i : i + 1], atol=1e-7, rtol=1e-5)
        np.testing.assert_allclose(single.rec, batched.rec[i : i + 1], atol=1e-7, rtol=1e-5)
        assert single.timesteps[0] == batched.timesteps[i]


def test_mixed_jobs_in_one_pass_equal_separate_passes(tiny_scorer, frames):
    """Many requests (prompts, sizes, K, weights) batched together change nobody's result."""
    big = np.random.default_rng(1).integers(0, 256, (3, 100, 140, 3), dtype=np.uint8)
    jobs = [
        job(frames[:3], [1, 2, 3]),
        job(big, [4, 5, 6], prompt="a dog walking", noise_samples=3),
        job(frames[3:5], [7, 8], w_align=10.0, w_rec=0.0, noise_range=(500, 600)),
    ]
    together = tiny_scorer.score(jobs)
    for j, terms in zip(jobs, together, strict=True):
        alone = tiny_scorer.score([j])[0]
        np.testing.assert_allclose(terms.reward, alone.reward, atol=1e-5, rtol=0)
    assert np.all((together[2].timesteps >= 500) & (together[2].timesteps < 600))


def test_same_seed_same_reward_other_seed_other_reward(tiny_scorer, frames):
    a = tiny_scorer.score([job(frames[:2], [5, 5])])[0]
    b = tiny_scorer.score([job(frames[:2], [5, 5])])[0]
    c = tiny_scorer.score([job(frames[:2], [6, 6])])[0]
    np.testing.assert_array_equal(a.reward, b.reward)
    assert not np.allclose(a.reward, c.reward)


def test_noise_level_stays_in_range(tiny_scorer, frames):
    terms = tiny_scorer.score([job(frames, range(8), noise_range=(400, 402))])[0]
    assert set(terms.timesteps.tolist()) <= {400, 401}


def test_noise_samples_first_draw_matches_k1():
    one = draw_frame_noise(7, (4, 8, 8), (400, 500), 1, vae_sample=True)
    four = draw_frame_noise(7, (4, 8, 8), (400, 500), 4, vae_sample=True)
    assert four.noise.shape == (4, 4, 8, 8) and four.timesteps.shape == (4,)
    torch.testing.assert_close(four.noise[0], one.noise[0])
    assert four.timesteps[0] == one.timesteps[0]
    torch.testing.assert_close(four.vae_noise, one.vae_noise)


def test_noise_samples_reduce_reward_spread_across_seeds(tiny_scorer, frames):
    frame = np.repeat(frames[:1], 24, axis=0)
    seeds = np.arange(24)
    k1 = tiny_scorer.score([job(frame, seeds, noise_samples=1)])[0]
    k4 = tiny_scorer.score([job(frame, seeds, noise_samples=4)])[0]
    assert k4.reward.std() < k1.reward.std()


def test_prompt_changes_the_reward_and_embeddings_are_cached(tiny_scorer, frames):
    a = tiny_scorer.score([job(frames[:2], [1, 2], prompt="a person standing")])[0]
    b = tiny_scorer.score([job(frames[:2], [1, 2], prompt="a red car")])[0]
    assert not np.allclose(a.align, b.align)
    assert "a red car" in tiny_scorer.embed._cache


def test_prompt_cache_is_bounded(tiny_model):
    scorer = DiffusionScorer(tiny_model, device="cpu", prompt_cache=3)
    for i in range(6):
        scorer.embed(f"prompt {i}")
    assert len(scorer.embed) == 3
    assert list(scorer.embed._cache) == ["prompt 3", "prompt 4", "prompt 5"]


@pytest.mark.parametrize("prediction_type", ["v_prediction", "sample"])
def test_other_prediction_types_load_and_score(tmp_path, prediction_type, frames):
    from tadpole.server.tiny import make_tiny_model

    path = make_tiny_model(tmp_path / prediction_type, prediction_type=prediction_type)
    scorer = DiffusionScorer(str(path), device="cpu")
    assert scorer.info.prediction_type == prediction_type
    terms = scorer.score([job(frames[:2], [1, 2])])[0]
    assert np.all(np.isfinite(terms.reward)) and np.all(terms.align >= 0)


def test_missing_model_folder_says_how_to_get_one(tmp_path):
    with pytest.raises(ModelNotFoundError, match="make-tiny-model"):
        DiffusionScorer(str(tmp_path / "nothing-here"), device="cpu")


def test_missing_hub_model_names_the_cache_and_the_download(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path))
    with pytest.raises(ModelNotFoundError) as e:
        DiffusionScorer("someone/not-in-the-cache", device="cpu")
    message = str(e.value)
    assert "someone/not-in-the-cache" in message and "hf download" in message


def test_incomplete_folder_is_rejected(tmp_path):
    (tmp_path / "unet").mkdir()
    with pytest.raises(ModelNotFoundError, match="missing vae"):
        DiffusionScorer(str(tmp_path), device="cpu")


def test_hub_id_loads_from_the_local_cache_only(tiny_model, tmp_path, monkeypatch):
    """A Hub id resolves to a snapshot in the local HF cache, with no network."""
    import shutil

    repo = tmp_path / "hub" / "models--tiny--sd"
    snapshot = repo / "snapshots" / ("0" * 40)
    shutil.copytree(tiny_model, snapshot)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text("0" * 40)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    import huggingface_hub.constants as c

    monkeypatch.setattr(c, "HF_HUB_CACHE", str(tmp_path / "hub"))
    scorer = DiffusionScorer("tiny/sd", device="cpu")
    assert scorer.info.model == "tiny/sd" and scorer.resolution == 64


def test_mock_scorer_is_deterministic_and_follows_content_and_prompt(frames):
    mock = MockScorer()
    a = mock.score([job(frames, range(8))])[0]
    b = mock.score([job(frames, range(8))])[0]
    np.testing.assert_array_equal(a.reward, b.reward)
    other_prompt = mock.score([job(frames, range(8), prompt="a dog")])[0]
    assert not np.allclose(a.reward, other_prompt.reward)
    flipped = mock.score([job(frames[:, ::-1].copy(), range(8))])[0]
    assert not np.allclose(a.reward, flipped.reward)
    one = mock.score([job(frames[:1], [0])])[0]
    np.testing.assert_allclose(one.reward, a.reward[:1], atol=1e-6)


def test_mock_latency_is_per_batch(frames):
    import time

    mock = MockScorer(latency_s=0.05)
    started = time.perf_counter()
    mock.score([job(frames, range(8)), job(frames, range(8))])
    assert 0.05 <= time.perf_counter() - started < 0.5


def test_an_image_request_is_windows_of_one_frame(frames):
    """One core: N frames as an image job, as N one-frame clips and as N one-frame windows of
    cached latents give the same terms; the mock's motion term is zero at n = 1."""
    from tadpole.server.mock import MockVideoScorer, frame_latents

    for mock in (MockScorer(), MockVideoScorer()):
        seeds = np.arange(10, 18, dtype=np.uint64)
        image = mock.score([job(frames, seeds)])[0]
        clips = mock.score(
            [
                ScoreJob.of_clip(frames[i : i + 1], [0], PROMPT, int(s), (400, 500))
                for i, s in enumerate(seeds)
            ]
        )
        latents = frame_latents(frames)
        windows = mock.score(
            [
                ScoreJob.of_window(latents[i : i + 1], PROMPT, int(s), (400, 500))
                for i, s in enumerate(seeds)
            ]
        )
        for i in range(len(frames)):
            assert clips[i].reward[0] == image.reward[i] == windows[i].reward[0]
            assert clips[i].timesteps[0] == image.timesteps[i]
