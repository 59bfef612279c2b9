"""Finding model weights locally and choosing device and dtype. Never touches the network."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

import torch

DType = Literal["auto", "float32", "float16", "bfloat16"]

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


def hf_cache_dir() -> str:
    """Where the local Hugging Face hub cache is."""
    from huggingface_hub.constants import HF_HUB_CACHE

    return str(HF_HUB_CACHE)


def resolve_model_dir(model: str, *, required: tuple[str, ...] = ("model_index.json",)) -> Path:
    """A local diffusers folder for `model`: the folder itself, or a Hub id's local snapshot.

    Raises ModelNotFoundError naming what was looked for and how to get it.
    """
    path = Path(model).expanduser()
    if path.exists():
        missing = [name for name in required if not (path / name).exists()]
        if missing:
            raise ModelNotFoundError(
                f"{path} is not a diffusers model folder: missing {', '.join(missing)}"
            )
        return path
    tiny = "or write a tiny random-weight test model with `tadpole make-tiny-model DIR`"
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
    missing = [name for name in required if not (snapshot / name).exists()]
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
