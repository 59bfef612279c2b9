"""`train-toy-model DIR`: train the toy text-conditioned diffusion model on cartpole frames.

    python -m tadpole.toy.train DIR [--task cartpole-swingup] [--minutes 20] [--seed 0]

1. Data: `frames` random states (cart position, pole angle) rendered fast at 64 x 64, plus
   the empty scene; captions from the pole angle (`tadpole.toy.captions`), a template drawn
   afresh each time a frame is used.
2. Model (`tadpole.toy.model`): a 6.1M-parameter UNet on pixel-unshuffled frames with the
   empty scene subtracted (16 x 16 x 48), conditioned on one frozen MiniLM sentence token.
3. Objective: x0 prediction with min(SNR, 5) weighting on SD's 1000-step scaled-linear
   schedule (t uniform), which equals the epsilon loss wherever SNR < 5, the noise levels the
   reward reads; caption dropout 0.15 trains the unconditional branch; zero-initialised output
   layer; AdamW with a linear warm-up; EMA weights are the ones saved.
   Predicting plain epsilon from scratch spends a short budget learning to copy the noise.
4. Every `eval_every` steps the EMA model is probed on held-out frames (upright vs hanging,
   t in [400, 500)): the AUC of each reward variant for "a pole pointing up".

Reproducible from the seed: the same seed, `steps`, torch build and thread count give the
same weights. `minutes` caps the optimisation's wall time; when it cuts a run short, train.json
records the steps done, and `--steps N --minutes 0` repeats the run exactly.
"""

from __future__ import annotations

import copy
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tadpole.config import parse
from tadpole.toy.config import TrainToyConfig

__all__ = ["TrainToyConfig", "main", "train"]

HELDOUT_SEED_OFFSET = 1_000_003
"""Held-out frames are drawn from seed + this, apart from the training frames."""


@dataclass
class CaptionTable:
    """Every caption's embedding and, per training frame, the captions that fit it."""

    embeddings: torch.Tensor
    """(V + 1, 1, D): the vocabulary's embeddings, then the empty caption's (index V)."""
    options: torch.Tensor
    """(N, max options) int64 indices into the vocabulary, padded with the first option."""
    counts: torch.Tensor
    """(N,) how many options each frame has."""

    @property
    def empty(self) -> int:
        """Index of the empty caption (the unconditional branch)."""
        return int(self.embeddings.shape[0]) - 1

    def draw(self, frames: torch.Tensor, dropout: float, gen: torch.Generator) -> torch.Tensor:
        """One caption embedding per frame index (B,) -> (B, 1, D); dropped ones are empty."""
        u = torch.rand(len(frames), generator=gen)
        pick = (u * self.counts[frames]).long().clamp(max=self.options.shape[1] - 1)
        index = self.options[frames, pick]  # (B,)
        dropped = torch.rand(len(frames), generator=gen) < dropout
        index = torch.where(dropped, torch.full_like(index, self.empty), index)
        return self.embeddings[index]  # (B, 1, D)


def caption_table(angles: np.ndarray, encoder: Any) -> CaptionTable:
    """Embed the vocabulary once (one prompt at a time, exactly as the scorer embeds prompts)."""
    from tadpole.toy.captions import captions_for, vocabulary

    vocab = vocabulary()
    where = {text: i for i, text in enumerate(vocab)}
    embeddings = torch.stack([encoder(text) for text in vocab] + [encoder("")]).float()
    per_frame = [[where[c] for c in captions_for(float(a))] for a in angles]
    width = max(len(o) for o in per_frame)
    options = torch.tensor([o + [o[0]] * (width - len(o)) for o in per_frame])
    counts = torch.tensor([len(o) for o in per_frame], dtype=torch.float32)
    return CaptionTable(embeddings, options, counts)


class EMA:
    """Exponential moving average of a model's parameters, with the usual early warm-up."""

    def __init__(self, model: torch.nn.Module, decay: float):
        self.model = copy.deepcopy(model).requires_grad_(False).eval()
        self.decay = decay
        self.updates = 0

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        """Move the average towards `model` by (1 - decay), decay ramping up from 0.1."""
        self.updates += 1
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        for ema, p in zip(self.model.parameters(), model.parameters(), strict=True):
            ema.lerp_(p, 1.0 - d)


def x0_loss(
    pred: torch.Tensor, x0: torch.Tensor, alpha_bar: torch.Tensor, gamma: float
) -> torch.Tensor:
    """mean over the batch of min(SNR, gamma) * mean((pred - x0)^2); SNR = a / (1 - a)."""
    snr = alpha_bar / (1.0 - alpha_bar)  # (B,)
    per_sample = ((pred.float() - x0) ** 2).reshape(len(x0), -1).mean(dim=1)  # (B,)
    return (snr.clamp(max=gamma) * per_sample).mean()


def probe(unet: Any, latents: Any, scheduler: Any, encoder: Any, heldout: Any) -> dict:
    """Held-out AUC (upright vs hanging, "a pole pointing up", t in [400, 500)) per variant."""
    from tadpole.server.diffusion import DiffusionScorer
    from tadpole.toy.captions import DOWN, UP, UPRIGHT_COS
    from tadpole.toy.evaluate import score_variants
    from tadpole.toy.metrics import auc

    scorer = DiffusionScorer.from_modules(
        copy.deepcopy(unet), copy.deepcopy(latents), scheduler, encoder
    )
    rewards = score_variants(scorer, heldout.frames, UP, DOWN, noise_range=(400, 500), seed=0)
    upright = np.cos(heldout.angles) > UPRIGHT_COS
    return {v: auc(r[upright], r[~upright]) for v, r in rewards.items()}


def train(config: TrainToyConfig, *, progress: bool = True) -> Path:
    """Render, caption, train and save the toy model; returns the folder."""
    from diffusers.utils import logging as diffusers_logging
    from tqdm import tqdm

    from tadpole.server.model_parts import SentenceTextEncoder, frames_to_pixels
    from tadpole.toy import model as toy_model
    from tadpole.toy.data import StateRenderer, render_poses, render_random

    diffusers_logging.set_verbosity_error()
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    started = time.perf_counter()
    with StateRenderer(config.task, seed=config.seed) as renderer:
        data = render_random(config.frames, config.seed, renderer=renderer)
        background = renderer.empty_scene()
        band = math.radians(25.0)
        heldout = render_poses(
            config.eval_frames // 2,
            config.seed + HELDOUT_SEED_OFFSET,
            [(0.0, band), (math.pi - band, math.pi)],
            renderer,
        )
    render_s = time.perf_counter() - started
    cpu = torch.device("cpu")
    encoder = SentenceTextEncoder(toy_model.SENTENCE_ENCODER, cpu, torch.float32)
    captions = caption_table(data.angles, encoder)

    torch.manual_seed(config.seed)
    unet = toy_model.build_unet()
    scheduler = toy_model.build_scheduler()
    latents = toy_model.build_latents(background, config.latent_scale)
    ema = EMA(unet, config.ema_decay)
    optimizer = torch.optim.AdamW(unet.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    alphas_cumprod = scheduler.alphas_cumprod.float()
    frames = torch.from_numpy(data.frames)  # (N, 64, 64, 3) uint8
    gen = torch.Generator().manual_seed(config.seed)
    params = sum(p.numel() for p in unet.parameters())

    curve: list[dict] = []
    losses: list[float] = []
    budget_s = config.minutes * 60.0 if config.minutes > 0 else math.inf
    total = config.steps if config.steps > 0 else None
    bar = tqdm(total=total, desc="train-toy-model", unit="step", disable=not progress)
    loop_started = time.perf_counter()
    step = 0
    stopped_by = "steps"
    unet.train()
    while total is None or step < total:
        if time.perf_counter() - loop_started >= budget_s:
            stopped_by = "minutes"
            break
        for group in optimizer.param_groups:
            group["lr"] = config.lr * min(1.0, (step + 1) / max(1, config.warmup_steps))
        index = torch.randint(len(frames), (config.batch_size,), generator=gen)  # (B,)
        pixels = frames_to_pixels(frames[index].numpy(), 64, cpu, torch.float32)  # (B,3,64,64)
        x0 = latents.encode(pixels) * config.latent_scale  # (B, 48, 16, 16)
        t = torch.randint(0, len(alphas_cumprod), (config.batch_size,), generator=gen)  # (B,)
        noise = torch.randn(x0.shape, generator=gen)  # (B, 48, 16, 16)
        x_t = scheduler.add_noise(x0, noise, t)
        text = captions.draw(index, config.caption_dropout, gen)  # (B, 1, D)
        pred = unet(x_t, t, encoder_hidden_states=text).sample  # x0 prediction
        loss = x0_loss(pred, x0, alphas_cumprod[t], config.snr_gamma)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(unet.parameters(), 1.0)
        optimizer.step()
        ema.update(unet)
        step += 1
        losses.append(loss.item())
        bar.update(1)
        if config.eval_every > 0 and step % config.eval_every == 0:
            curve.append(
                _probe_point(step, loop_started, losses, ema, latents, scheduler, encoder, heldout)
            )
            bar.set_postfix(
                loss=f"{curve[-1]['loss']:.4f}", auc=f"{curve[-1]['auc']['contrastive']:.3f}"
            )
        elif step % 10 == 0:
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}")
    bar.close()
    train_s = time.perf_counter() - loop_started
    if not curve or curve[-1]["step"] != step:
        curve.append(
            _probe_point(step, loop_started, losses, ema, latents, scheduler, encoder, heldout)
        )
    record = {
        "command": reproduce_command(config, step),
        "config": asdict(config),
        "steps": step,
        "stopped_by": stopped_by,
        "parameters": params,
        "render_seconds": round(render_s, 1),
        "train_seconds": round(train_s, 1),
        "samples_per_second": round(step * config.batch_size / max(train_s, 1e-9), 1),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "heldout_curve": curve,
    }
    out = toy_model.save_model(Path(config.dir), ema.model, latents, scheduler, record)
    print(
        f"train-toy-model: {step} steps in {train_s / 60:.1f} min ({record['samples_per_second']} "
        f"samples/s, stopped by {stopped_by}); held-out AUC contrastive "
        f"{curve[-1]['auc']['contrastive']:.3f}, rec {curve[-1]['auc']['rec']:.3f}, paper "
        f"{curve[-1]['auc']['paper']:.3f}; wrote {out} ({toy_model.folder_size_mb(out):.1f} MB)",
        flush=True,
    )
    return out


def _probe_point(
    step: int,
    loop_started: float,
    losses: list[float],
    ema: EMA,
    latents: Any,
    scheduler: Any,
    encoder: Any,
    heldout: Any,
) -> dict:
    """One point of the held-out curve: step, minutes, recent loss, AUC per variant."""
    return {
        "step": step,
        "minutes": round((time.perf_counter() - loop_started) / 60.0, 2),
        "loss": float(np.mean(losses[-50:])) if losses else float("nan"),
        "auc": probe(ema.model, latents, scheduler, encoder, heldout),
    }


def reproduce_command(config: TrainToyConfig, steps: int) -> str:
    """The command that repeats this run exactly: its non-default flags, `steps`, no time cap."""
    import dataclasses

    defaults = TrainToyConfig(dir=config.dir)
    flags = [f"--seed {config.seed}", f"--steps {steps}", "--minutes 0"]
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if f.name not in ("dir", "seed", "steps", "minutes") and value != getattr(defaults, f.name):
            flags.append(f"--{f.name.replace('_', '-')} {value}")
    return f"python -m tadpole.toy.train {config.dir} " + " ".join(flags)


def main(argv: list[str] | None = None) -> int:
    """Entry point: `tadpole train-toy-model DIR [flags]`."""
    from tadpole.server.models import offline

    argv = sys.argv[1:] if argv is None else argv
    config = parse(TrainToyConfig, argv, prog="tadpole train-toy-model")
    offline()
    train(config)
    return 0


if __name__ == "__main__":
    sys.exit(main())
