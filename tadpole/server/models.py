"""Finding model weights locally and choosing device and dtype. Never touches the network."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

import torch

DType = Literal["auto", "float32", "float16", "bfloat16"]

WeightsVariant = Literal["auto", "default", "fp16"]
"""Which weight files of a model folder to load: auto (the plain files, else the fp16
variant when a part holds only `*.fp16.*` files), default (plain only) or fp16."""

WEIGHTS_VARIANTS: tuple[str, ...] = ("auto", "default", "fp16")

_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}


class ModelNotFoundError(FileNotFoundError):
    """The model is neither a local folder nor in the local Hugging Face cache."""


def resolve_device(device: str = "auto") -> torch.device:
    """'auto' is the first CUDA device when there is one, else the CPU."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def resolve_dtype(dtype: DType, device: torch.device) -> torch.dtype:
    """'auto' is float16 on a GPU and float32 on the CPU."""
    if dtype == "auto":
        return torch.float16 if device.type == "cuda" else torch.float32
    if dtype not in _DTYPES:
        raise ValueError(f"dtype must be one of auto, {', '.join(_DTYPES)}; got {dtype!r}")
    if dtype == "float16" and device.type == "cpu":
        raise ValueError("float16 on the CPU is not supported: use float32 (or bfloat16)")
    return _DTYPES[dtype]


def check_device_dtype(device: str, dtype: str) -> tuple[torch.device, torch.dtype]:
    """The device and dtype a scorer will use, or ValueError naming the bad choice.

    Called by entry points before anything slow (binding a port, loading weights).
    """
    try:
        resolved = resolve_device(device)
    except RuntimeError as e:  # torch's "Invalid device string" / "Expected one of cpu, ..."
        raise ValueError(f"device {device!r} is not a device: {e}") from None
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r}: no CUDA device here; use cpu (or auto)")
    if resolved.type == "cuda" and resolved.index is not None:
        if resolved.index >= torch.cuda.device_count():
            raise ValueError(
                f"device {device!r}: there are {torch.cuda.device_count()} CUDA devices"
            )
    if resolved.type not in ("cpu", "cuda"):
        raise ValueError(f"device {device!r}: only cpu and cuda devices are supported")
    return resolved, resolve_dtype(dtype, resolved)  # type: ignore[arg-type]


_WEIGHT_SUFFIXES = (".safetensors", ".bin", ".safetensors.index.json", ".bin.index.json")


def _variant_of(name: str) -> str | None:
    """A weight file's variant: "fp16" for model.fp16.safetensors, None for model.safetensors."""
    stem = next(name[: -len(s)] for s in _WEIGHT_SUFFIXES[::-1] if name.endswith(s))
    stem = stem.split("-0")[0]  # shards: model-00001-of-00002
    return stem.rsplit(".", 1)[1] if "." in stem else None


def weights_variant(part: Path, variant: WeightsVariant = "auto") -> str | None:
    """The `variant=` to load a model part's folder (unet/, vae/, ...) with: None or "fp16".

    auto: the plain weight files if there are any, else the fp16 variant if that is all the
    part holds (SD downloads often hold only `*.fp16.safetensors`). ModelNotFoundError when
    the chosen files are not there, naming what is.
    """
    if variant not in WEIGHTS_VARIANTS:
        raise ValueError(
            f"weights variant must be one of {', '.join(WEIGHTS_VARIANTS)}; got {variant!r}"
        )
    if not part.is_dir():
        return None if variant != "fp16" else "fp16"  # from_pretrained names what is missing
    weights = sorted(f.name for f in part.iterdir() if f.name.endswith(_WEIGHT_SUFFIXES))
    fp16 = [n for n in weights if _variant_of(n) == "fp16"]
    plain = [n for n in weights if _variant_of(n) is None]
    if variant == "auto":
        variant = "fp16" if fp16 and not plain else "default"
    chosen = fp16 if variant == "fp16" else plain
    if weights and not chosen:
        raise ModelNotFoundError(
            f"{part} has no {'fp16-variant' if variant == 'fp16' else 'plain'} weight files "
            f"(it holds {', '.join(weights)}); pass weights variant "
            f"{'default' if variant == 'fp16' else 'fp16'} or auto"
        )
    return "fp16" if variant == "fp16" else None


def load_part(
    cls: Any,
    path: Path,
    subfolder: str | None,
    dtype: torch.dtype,
    variant: WeightsVariant = "auto",
    **kwargs: Any,
) -> Any:
    """`cls.from_pretrained` of one part of a local model folder, local files only.

    Loads the weights variant `weights_variant` picks (an fp16 snapshot is upcast to `dtype`
    on load), and turns a missing or unreadable file into ModelNotFoundError naming it.
    """
    part = path / subfolder if subfolder else path
    chosen = weights_variant(part, variant)
    if subfolder:
        kwargs["subfolder"] = subfolder
    try:
        return cls.from_pretrained(
            path,
            local_files_only=True,
            torch_dtype=dtype,
            variant=chosen,
            **kwargs,
        )
    except OSError as e:  # diffusers and transformers: "no file named ..."
        raise ModelNotFoundError(f"cannot load {part}: {e}") from None


def check_prompt_tokens(tokenizer: Any, prompt: str) -> None:
    """ValueError with the count if `prompt` has more tokens than the text encoder takes.

    CLIP takes 77 tokens, start and end included; diffusers and the authors' code cut a
    longer prompt silently, so its end would not count. Refused here instead.
    """
    limit = int(tokenizer.model_max_length)
    count = len(tokenizer(prompt, truncation=False).input_ids)  # with start and end tokens
    if count > limit:
        raise ValueError(
            f"prompt is {count} tokens long; the text encoder takes {limit} (start and end "
            f"included): shorten it by {count - limit} tokens"
        )


def hf_cache_dir() -> str:
    """Where the local Hugging Face hub cache is."""
    from huggingface_hub.constants import HF_HUB_CACHE

    return str(HF_HUB_CACHE)


MODEL_FILES = ("model_index.json", "tadpole.json")
"""A model folder has one of these at its top: a diffusers pipeline's index, or the spec of a
model the project made (the toy model; `tadpole.server.model_parts.MODEL_SPEC_FILE`)."""


def _missing(folder: Path, required: tuple[str, ...] | None) -> list[str]:
    """What `folder` lacks: each of `required`, or (None) one of MODEL_FILES."""
    if required is None:
        found = any((folder / name).exists() for name in MODEL_FILES)
        return [] if found else [" or ".join(MODEL_FILES)]
    return [name for name in required if not (folder / name).exists()]


def resolve_model_dir(model: str, *, required: tuple[str, ...] | None = None) -> Path:
    """A local model folder for `model`: the folder itself, a shipped model's folder (by its
    name, `toy-cartpole`: `tadpole.models.PACKAGED`), or a Hub id's local snapshot. It must
    hold `required` (default: a diffusers `model_index.json` or a `tadpole.json`).

    Raises ModelNotFoundError naming what was looked for and how to get it.
    """
    from tadpole.models import PACKAGED, packaged

    path = Path(packaged(model) or model).expanduser()
    if path.exists():
        missing = _missing(path, required)
        if missing:
            raise ModelNotFoundError(
                f"{path} is not a diffusers model folder: missing {', '.join(missing)}"
            )
        return path
    tiny = (
        f"a shipped model ({', '.join(PACKAGED)}), or write a tiny random-weight test model "
        "with `tadpole make-tiny-model DIR`"
    )
    looks_like_id = model.count("/") == 1 and not model.startswith((".", "/", "~"))
    if not looks_like_id:
        raise ModelNotFoundError(
            f"model folder {path.resolve()} does not exist; pass a diffusers model folder or "
            f"a Hub id in the local Hugging Face cache, {tiny}"
        )
    how = (
        f"get it on a machine with network with `hf download {model}` (it lands in the "
        f"Hugging Face cache; copy that cache here or set HF_HOME), pass a local folder "
        f"instead, {tiny}"
    )
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import LocalEntryNotFoundError

    try:
        snapshot = Path(snapshot_download(repo_id=model, local_files_only=True))
    except (LocalEntryNotFoundError, FileNotFoundError, OSError) as e:
        raise ModelNotFoundError(
            f"model {model!r} not found: no local folder {str(path)!r} and not in the "
            f"Hugging Face cache at {hf_cache_dir()}; {how}"
        ) from e
    missing = _missing(snapshot, required)
    if missing:
        raise ModelNotFoundError(
            f"model {model!r} in the Hugging Face cache ({snapshot}) is incomplete: missing "
            f"{', '.join(missing)}; {how}"
        )
    return snapshot


def offline() -> None:
    """Make Hugging Face libraries refuse the network for the rest of this process, and quiet.

    Called once at process entry points, before any Hugging Face import.
    """
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    os.environ.setdefault("HF_HUB_DISABLE_TELEMETRY", "1")
    os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")
    os.environ.setdefault("DIFFUSERS_VERBOSITY", "error")
