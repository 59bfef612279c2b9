"""`DiffusionScorer`: TADPoLe rewards from a frozen Stable-Diffusion-format model.

Frames of any H x W are resized to the model's resolution (bilinear), normalised to [-1, 1]
(the authors' release forgets the /255), VAE-encoded with the scaling factor, noised with the
model's own scheduler, and scored in ONE UNet pass over [uncond; cond] for the whole batch.
Each frame's noise level, source noise and VAE sample come from its own seed, so a frame's
terms are the same alone or inside any batch (the authors' repeat_interleave/chunk batching
is only right for one frame).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from tadpole.server.invariant import make_batch_invariant
from tadpole.server.models import DType, resolve_device, resolve_dtype, resolve_model_dir
from tadpole.server.reward import PredictionType, align_rec, to_epsilon
from tadpole.server.scorer import (
    FrameTerms,
    ScoreJob,
    ScorerInfo,
    draw_batch_noise,
    split_terms,
)


def frames_to_pixels(
    frames: np.ndarray, resolution: int, device: torch.device, dtype: torch.dtype
) -> torch.Tensor:
    """(N, H, W, 3) uint8 -> (N, 3, R, R) in [-1, 1], resized bilinearly to R = resolution."""
    x = torch.from_numpy(np.require(frames, requirements=["C", "W"])).to(
        device
    )  # (N, H, W, 3) uint8
    x = x.permute(0, 3, 1, 2).float() / 255.0  # (N, 3, H, W) in [0, 1]
    if x.shape[-2:] != (resolution, resolution):
        shrink = x.shape[-2] > resolution or x.shape[-1] > resolution
        x = F.interpolate(
            x,
            size=(resolution, resolution),
            mode="bilinear",
            align_corners=False,
            antialias=shrink,
        )
    return (x * 2.0 - 1.0).clamp(-1.0, 1.0).to(dtype).contiguous()  # NCHW memory layout


class TextEmbeddings:
    """Prompt -> text-encoder hidden states, with a bounded LRU cache. Thread-safe."""

    def __init__(self, tokenizer, text_encoder, device: torch.device, capacity: int = 256):
        self.tokenizer = tokenizer
        self.text_encoder = text_encoder
        self.device = device
        self.capacity = capacity
        self._cache: OrderedDict[str, torch.Tensor] = OrderedDict()
        self._lock = threading.Lock()

    @torch.inference_mode()
    def _encode(self, prompt: str) -> torch.Tensor:
        ids = self.tokenizer(
            prompt,
            padding="max_length",
            max_length=self.tokenizer.model_max_length,
            truncation=True,
            return_tensors="pt",
        ).input_ids.to(self.device)
        return self.text_encoder(ids)[0][0]  # (L, D)

    def __call__(self, prompt: str) -> torch.Tensor:
        """(L, D) hidden states for one prompt."""
        with self._lock:
            hit = self._cache.get(prompt)
            if hit is not None:
                self._cache.move_to_end(prompt)
                return hit
        emb = self._encode(prompt)
        with self._lock:
            self._cache[prompt] = emb
            while len(self._cache) > self.capacity:
                self._cache.popitem(last=False)
        return emb

    def __len__(self) -> int:
        return len(self._cache)


class DiffusionScorer:
    """Scores frames with a frozen diffusers StableDiffusion-format pipeline folder or Hub id."""

    def __init__(
        self,
        model: str,
        *,
        device: str = "auto",
        dtype: DType = "auto",
        uncond_prompt: str = "",
        vae_sample: bool = True,
        prompt_cache: int = 256,
        batch_invariant: bool | None = None,
    ):
        import diffusers
        import transformers
        from diffusers import AutoencoderKL, UNet2DConditionModel
        from transformers import CLIPTextModel, CLIPTokenizer

        diffusers.utils.logging.disable_progress_bar()
        transformers.utils.logging.disable_progress_bar()

        self.device = resolve_device(device)
        self.dtype = resolve_dtype(dtype, self.device)
        self.vae_sample = vae_sample
        path = resolve_model_dir(
            model, required=("unet", "vae", "text_encoder", "tokenizer", "scheduler")
        )
        load = {"local_files_only": True, "torch_dtype": self.dtype}
        self.unet = UNet2DConditionModel.from_pretrained(path, subfolder="unet", **load)
        self.vae = AutoencoderKL.from_pretrained(path, subfolder="vae", **load)
        text_encoder = CLIPTextModel.from_pretrained(path, subfolder="text_encoder", **load)
        tokenizer = CLIPTokenizer.from_pretrained(
            path, subfolder="tokenizer", local_files_only=True
        )
        self.scheduler = _load_scheduler(path)
        for module in (self.unet, self.vae, text_encoder):
            module.requires_grad_(False).eval().to(self.device)
        if batch_invariant is None:  # on by default on the CPU, where it costs nothing
            batch_invariant = self.device.type == "cpu"
        if batch_invariant:
            make_batch_invariant(self.unet)
            make_batch_invariant(self.vae)
        self.embed = TextEmbeddings(tokenizer, text_encoder, self.device, prompt_cache)
        self.uncond_prompt = uncond_prompt
        self.vae_scale = 2 ** (len(self.vae.config.block_out_channels) - 1)
        self.resolution = int(self.unet.config.sample_size) * self.vae_scale
        self.latent_shape = (
            int(self.unet.config.in_channels),
            int(self.unet.config.sample_size),
            int(self.unet.config.sample_size),
        )
        self.scaling_factor = float(self.vae.config.scaling_factor)
        self.prediction_type: PredictionType = self.scheduler.config.prediction_type
        self.alphas_cumprod = self.scheduler.alphas_cumprod.to(self.device, torch.float32)
        self.info = ScorerInfo(
            kind="diffusion",
            model=model,
            dtype=str(self.dtype).removeprefix("torch."),
            device=str(self.device),
            resolution=self.resolution,
            prediction_type=self.prediction_type,
            num_train_timesteps=int(self.scheduler.config.num_train_timesteps),
        )

    @torch.inference_mode()
    def encode(self, pixels: torch.Tensor, vae_noise: torch.Tensor | None) -> torch.Tensor:
        """(N, 3, R, R) in [-1, 1] -> scaled VAE latents (N, C, h, w), sampled with the noise."""
        dist = self.vae.encode(pixels).latent_dist
        z = dist.mean
        if vae_noise is not None:
            z = z + dist.std * vae_noise.to(self.device, z.dtype)
        return z * self.scaling_factor

    @torch.inference_mode()
    def predict_noise(
        self, x_t: torch.Tensor, t: torch.Tensor, cond: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One UNet pass over [uncond; cond] -> (eps_uncond, eps_cond), each (M, C, h, w)."""
        m = x_t.shape[0]
        uncond = self.embed(self.uncond_prompt).expand(m, -1, -1)  # (M, L, D)
        out = self.unet(
            torch.cat([x_t, x_t]),  # (2M, C, h, w)
            torch.cat([t, t]),
            encoder_hidden_states=torch.cat([uncond, cond]),  # (2M, L, D)
        ).sample
        pred_uncond, pred_cond = out.chunk(2)
        a = self.alphas_cumprod[t]  # (M,)
        return (
            to_epsilon(pred_uncond, x_t, a, self.prediction_type),
            to_epsilon(pred_cond, x_t, a, self.prediction_type),
        )

    @torch.inference_mode()
    def score(self, jobs: Sequence[ScoreJob]) -> list[FrameTerms]:
        """All jobs' frames (and their K noise draws) in one VAE pass and one UNet pass."""
        t, eps, vae_noise = draw_batch_noise(jobs, self.latent_shape, vae_sample=self.vae_sample)
        # Requests may differ in H x W: each is resized on its own, then all are stacked.
        pixels = torch.cat(
            [frames_to_pixels(j.frames, self.resolution, self.device, self.dtype) for j in jobs]
        )  # (F, 3, R, R)
        x0 = self.encode(pixels, vae_noise)  # (F, C, h, w)
        repeats = torch.tensor(
            [j.noise_samples for j in jobs for _ in range(j.n)], device=self.device
        )
        x0 = x0.repeat_interleave(repeats, dim=0)  # (M, C, h, w), frame-major draws
        t = t.to(self.device)
        eps = eps.to(self.device, x0.dtype)
        x_t = self.scheduler.add_noise(x0, eps, t)
        cond = torch.cat(
            [self.embed(j.prompt).expand(j.n * j.noise_samples, -1, -1) for j in jobs]
        )  # (M, L, D)
        eps_uncond, eps_cond = self.predict_noise(x_t, t, cond)
        align, rec = align_rec(eps, eps_uncond, eps_cond)  # (M,), (M,)
        return split_terms(jobs, align, rec, t)


def _load_scheduler(path):
    """The model's own noise scheduler, by the class its config names."""
    import diffusers

    config = diffusers.DDPMScheduler.load_config(path, subfolder="scheduler", local_files_only=True)
    cls = getattr(diffusers, config.get("_class_name", "DDPMScheduler"), None)
    if cls is None or not hasattr(cls, "add_noise"):
        raise ValueError(f"unsupported scheduler {config.get('_class_name')!r} in {path}")
    return cls.from_config(config)
