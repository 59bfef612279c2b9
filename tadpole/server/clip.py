"""`ClipScorer`: VLM-RM's CLIP reward behind the same `Scorer` interface as the diffusion models.

VLM-RM (Rocamonde et al., 2023, "Vision-Language Models are Zero-Shot Reward Models for
Reinforcement Learning") scores a frame s against a goal prompt with CLIP embeddings, all
normalised to unit length: x = CLIP_image(s), g = CLIP_text(goal), b = CLIP_text(baseline),

    R(s) = 1 - 1/2 || (alpha P + (1 - alpha) I) (x - g) ||^2

where P projects onto the line through b and g (direction g - b): "goal-baseline
regularisation". alpha = 0 is the plain CLIP reward (1 - ||x - g||^2 / 2 = x . g); alpha = 1
keeps only the component along g - b. The baseline describes the environment without the goal
("a humanoid robot" for "a humanoid robot kneeling"); VLM-RM's configs use alpha = 0.5.

Here the goal is the request's prompt. The baseline is the server's `--clip-baseline`, or the
request's negative prompt when it is a contrastive request (the same idea: prompt against
another prompt). The reward needs no noise: a request's noise range, weights and noise samples
are not used, `align` carries the CLIP similarity x . g, `rec` is 0 and `timesteps` 0.

The model is transformers' `CLIPModel` (a local folder or a Hub id in the local Hugging Face
cache, local files only; VLM-RM used OpenCLIP ViT-g-14 laion2b_s34b_b88k, whose transformers
copy is `CLIP_MODEL`). Frames are preprocessed as `CLIPImageProcessor` does (shortest side
resized bicubically, centre crop, the model's mean and std), in torch, for a whole batch.
`make_tiny_clip` writes a tiny random-weight CLIP for offline tests.

ViCLIP (the video counterpart, ViCLIP-RM in the TADPoLe paper) is not here: its weights ship
with custom model code (InternVideo's), which no offline transformers loader covers.
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from tadpole.common.defaults import CLIP_MODEL as CLIP_MODEL
from tadpole.server.models import (
    DType,
    ModelNotFoundError,
    check_prompt_tokens,
    load_part,
    resolve_device,
    resolve_dtype,
    resolve_model_dir,
)
from tadpole.server.scorer import FrameTerms, ScoreJob, ScorerInfo

CLIP_ALPHA = 0.5
"""VLM-RM's alpha (its configs): how far the embedding space is projected onto g - b."""

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def vlmrm_reward(
    x: torch.Tensor, goal: torch.Tensor, baseline: torch.Tensor, alpha: float
) -> torch.Tensor:
    """VLM-RM's reward of image embeddings x (N, D) for a goal (D,) and baseline (D,) embedding.

    All three are normalised here. The projection onto the line through b and g is applied as
    P v = (v . d) d / (d . d), d = g - b; a goal equal to its baseline has no line (P = 0).
    """
    x = F.normalize(x.float(), dim=-1)  # (N, D)
    g = F.normalize(goal.float(), dim=-1)  # (D,)
    b = F.normalize(baseline.float(), dim=-1)  # (D,)
    d = g - b  # (D,)
    v = x - g  # (N, D)
    along = (v * d).sum(-1, keepdim=True) * d / (d * d).sum().clamp(min=1e-12)  # (N, D): P v
    m = alpha * along + (1.0 - alpha) * v  # (alpha P + (1 - alpha) I) v
    return 1.0 - 0.5 * m.pow(2).sum(dim=-1)  # (N,)


def check_alpha(alpha: float) -> float:
    """alpha, or ValueError unless it is in [0, 1]."""
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"clip alpha must be in [0, 1], got {alpha}")
    return float(alpha)


class ClipScorer:
    """VLM-RM's CLIP reward (module doc); fits `tadpole.server.scorer.Scorer`."""

    kind = "clip"
    """ScorerInfo.kind."""

    def __init__(
        self,
        model: str = CLIP_MODEL,
        *,
        baseline: str = "",
        alpha: float = CLIP_ALPHA,
        device: str = "auto",
        dtype: DType = "auto",
        prompt_cache: int = 256,
        batch_invariant: bool | None = None,
    ):
        import transformers
        from transformers import CLIPModel, CLIPTokenizer

        transformers.utils.logging.disable_progress_bar()
        self.alpha = check_alpha(alpha)
        self.baseline = baseline
        self.device = resolve_device(device)
        self.dtype = resolve_dtype(dtype, self.device)
        path = resolve_clip_dir(model)
        self.model = load_part(CLIPModel, path, None, self.dtype)
        self.model.requires_grad_(False).eval().to(self.device)
        self.tokenizer = CLIPTokenizer.from_pretrained(path, local_files_only=True)
        if batch_invariant is None:  # as the diffusion scorers: on by default on the CPU
            batch_invariant = self.device.type == "cpu"
        self.batch_invariant = bool(batch_invariant)
        if self.batch_invariant:
            from tadpole.server.invariant import make_batch_invariant

            make_batch_invariant(self.model)
        pre = _preprocessor(path, int(self.model.config.vision_config.image_size))
        self.size, self.crop = pre["size"], pre["crop"]
        self.mean = torch.tensor(pre["mean"], device=self.device).reshape(1, 3, 1, 1)
        self.std = torch.tensor(pre["std"], device=self.device).reshape(1, 3, 1, 1)
        self._texts: OrderedDict[str, torch.Tensor] = OrderedDict()
        self._capacity = prompt_cache
        self._lock = threading.Lock()
        self.info = ScorerInfo(
            kind=self.kind,
            model=model,
            dtype=str(self.dtype).removeprefix("torch."),
            device=str(self.device),
            resolution=self.crop,
            prediction_type="none",
            num_train_timesteps=1000,  # noise ranges are validated as usual, then unused
        )
        self.check_prompt(baseline)

    def check_prompt(self, prompt: str) -> None:
        """ValueError with the token count if `prompt` does not fit CLIP's 77 tokens."""
        check_prompt_tokens(self.tokenizer, prompt)

    @torch.inference_mode()
    def embed_text(self, prompt: str) -> torch.Tensor:
        """(D,) unit CLIP text embedding of one prompt (cached)."""
        with self._lock:
            hit = self._texts.get(prompt)
            if hit is not None:
                self._texts.move_to_end(prompt)
                return hit
        self.check_prompt(prompt)
        batch = self.tokenizer(prompt, padding=True, return_tensors="pt").to(self.device)
        out = self.model.text_model(
            input_ids=batch["input_ids"], attention_mask=batch["attention_mask"]
        )
        emb = F.normalize(self.model.text_projection(out.pooler_output)[0].float(), dim=-1)
        with self._lock:
            self._texts[prompt] = emb
            while len(self._texts) > self._capacity:
                self._texts.popitem(last=False)
        return emb

    def pixels(self, frames: np.ndarray) -> torch.Tensor:
        """(N, H, W, 3) uint8 -> (N, 3, crop, crop): CLIPImageProcessor's steps, in torch."""
        x = torch.from_numpy(np.require(frames, requirements=["C", "W"])).to(self.device)
        x = x.permute(0, 3, 1, 2).float() / 255.0  # (N, 3, H, W) in [0, 1]
        h, w = x.shape[-2:]
        scale = self.size / min(h, w)  # shortest side -> size, aspect kept
        size = (max(self.crop, round(h * scale)), max(self.crop, round(w * scale)))
        if size != (h, w):
            x = F.interpolate(x, size=size, mode="bicubic", align_corners=False, antialias=True)
        top, left = (size[0] - self.crop) // 2, (size[1] - self.crop) // 2
        x = x[..., top : top + self.crop, left : left + self.crop].clamp(0.0, 1.0)
        return ((x - self.mean) / self.std).to(self.dtype)  # (N, 3, crop, crop)

    @torch.inference_mode()
    def embed_images(self, frames: Sequence[np.ndarray]) -> torch.Tensor:
        """Batches of any H x W -> (F, D) unit image embeddings, in one vision pass."""
        pixels = torch.cat([self.pixels(f) for f in frames])  # (F, 3, crop, crop)
        # batch-invariant: one frame per call (transformers' attention sees the batch)
        parts = pixels.split(1) if self.batch_invariant else [pixels]
        pooled = torch.cat([self.model.vision_model(pixel_values=p).pooler_output for p in parts])
        return F.normalize(self.model.visual_projection(pooled).float(), dim=-1)  # (F, D)

    @torch.inference_mode()
    def score(self, jobs: Sequence[ScoreJob]) -> list[FrameTerms]:
        """Every job's frames in one CLIP pass; each job's VLM-RM reward against its prompt."""
        if any(j.frames is None for j in jobs):
            raise ValueError("the clip scorer scores frames, not cached latents")
        x = self.embed_images([j.frames for j in jobs if j.frames is not None])  # (F, D)
        out, start = [], 0
        for job in jobs:
            xs = x[start : start + job.n]  # (n, D)
            start += job.n
            g = self.embed_text(job.prompt)
            b = self.embed_text(job.negative_prompt or self.baseline)  # only contrastive has one
            reward = vlmrm_reward(xs, g, b, self.alpha)
            zero = np.zeros(job.n, np.float32)
            out.append(
                FrameTerms(
                    reward=reward.cpu().numpy().astype(np.float32),
                    align=(xs * g).sum(-1).cpu().numpy().astype(np.float32),  # x . g
                    rec=zero,
                    timesteps=np.zeros(job.n, np.int32),
                    rec_negative=zero.copy() if job.contrastive else None,
                )
            )
        return out


def resolve_clip_dir(model: str) -> Path:
    """The local folder of a CLIP model (a folder, or a Hub id in the local HF cache); else
    ModelNotFoundError saying how to get it (`tadpole.server.models.resolve_model_dir`'s)."""
    try:
        return resolve_model_dir(model, required=("config.json",))
    except ModelNotFoundError as e:
        text = str(e).replace("a diffusers model folder", "a transformers CLIP folder")
        text = text.replace("`tadpole make-tiny-model DIR`", "`tadpole make-tiny-model DIR --clip`")
        text = text.replace(", a shipped model (toy-cartpole)", "")
        raise ModelNotFoundError(text) from None


def _preprocessor(path: Path, image_size: int) -> dict:
    """Resize size, crop size, mean and std from the folder's preprocessor_config.json."""
    file = path / "preprocessor_config.json"
    body = json.loads(file.read_text()) if file.exists() else {}

    def side(value: Any, key: str) -> int:
        if isinstance(value, dict):
            return int(value.get(key) or value.get("height") or image_size)
        return int(value) if value else image_size

    return {
        "size": side(body.get("size"), "shortest_edge"),
        "crop": side(body.get("crop_size"), "height"),
        "mean": tuple(body.get("image_mean", CLIP_MEAN)),
        "std": tuple(body.get("image_std", CLIP_STD)),
    }


def make_tiny_clip(out_dir: str | Path, *, image_size: int = 32, seed: int = 0) -> Path:
    """Write a tiny random-weight transformers CLIP folder to `out_dir` (same seed, same weights).

    It loads through exactly `ClipScorer`'s path; its rewards mean nothing (random weights).
    """
    import transformers
    from transformers import CLIPConfig, CLIPModel, CLIPTokenizer

    from tadpole.server.tiny import _byte_level_vocab

    if image_size % 8 or image_size < 16:
        raise ValueError(f"image_size must be a multiple of 8 and at least 16, got {image_size}")
    out = Path(out_dir)
    transformers.utils.logging.disable_progress_bar()
    torch.manual_seed(seed)
    vocab = _byte_level_vocab()
    tokenizer = CLIPTokenizer(vocab=vocab, merges=[], model_max_length=77)
    config = CLIPConfig(
        text_config={
            "vocab_size": len(vocab),
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "max_position_embeddings": 77,
            "bos_token_id": vocab["<|startoftext|>"],
            "eos_token_id": vocab["<|endoftext|>"],
            "pad_token_id": vocab["<|endoftext|>"],
        },
        vision_config={
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "image_size": image_size,
            "patch_size": 8,
        },
        projection_dim=16,
    )
    CLIPModel(config).save_pretrained(out, safe_serialization=True)
    tokenizer.save_pretrained(out)
    preprocessor = {  # CLIPImageProcessor's file (written by hand: it needs no torchvision)
        "image_processor_type": "CLIPImageProcessor",
        "do_resize": True,
        "size": {"shortest_edge": image_size},
        "resample": 3,
        "do_center_crop": True,
        "crop_size": {"height": image_size, "width": image_size},
        "do_rescale": True,
        "rescale_factor": 1 / 255,
        "do_normalize": True,
        "image_mean": list(CLIP_MEAN),
        "image_std": list(CLIP_STD),
    }
    (out / "preprocessor_config.json").write_text(json.dumps(preprocessor, indent=2) + "\n")
    return out
