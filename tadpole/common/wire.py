"""The frame codec shared by every client and server: numpy uint8 <-> raw bytes + shape.

Frames travel as raw row-major uint8 bytes with an explicit shape (N, H, W, 3); nothing on
the wire is ever unpickled. numpy only, so the client library installs light.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


class WireError(ValueError):
    """Bytes and shape that do not describe a valid frame batch; the message is one line."""


def as_frame_batch(frames: np.ndarray) -> np.ndarray:
    """One frame (H, W, 3) or a batch (N, H, W, 3) of uint8 -> a contiguous (N, H, W, 3) batch."""
    frames = np.asarray(frames)
    if frames.dtype != np.uint8:
        raise WireError(f"frames must be uint8, got {frames.dtype}")
    if frames.ndim == 3:
        frames = frames[None]
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise WireError(f"frames must be (H, W, 3) or (N, H, W, 3) RGB, got {frames.shape}")
    if frames.shape[0] == 0:
        raise WireError("empty batch: no frames")
    return np.ascontiguousarray(frames)


def encode_frames(frames: np.ndarray) -> tuple[bytes, list[int]]:
    """uint8 frames -> (raw bytes, [N, H, W, 3])."""
    batch = as_frame_batch(frames)
    return batch.tobytes(), [int(d) for d in batch.shape]


def decode_frames(
    data: bytes, shape: Sequence[int], *, max_frames: int, max_side: int
) -> np.ndarray:
    """Raw bytes + shape -> a writable (N, H, W, 3) uint8 array, or WireError saying why not."""
    shape = [int(d) for d in shape]
    if len(shape) != 4:
        raise WireError(f"shape must be (N, H, W, 3), got {len(shape)} dimensions: {shape}")
    n, h, w, c = shape
    if c != 3:
        raise WireError(f"frames must have 3 channels (RGB), shape says {c}")
    if n <= 0:
        raise WireError("empty batch: shape N must be at least 1" if n == 0 else f"N={n} < 0")
    if n > max_frames:
        raise WireError(f"{n} frames in one request; the limit is {max_frames}")
    if h <= 0 or w <= 0:
        raise WireError(f"frame height and width must be positive, got {h}x{w}")
    if h > max_side or w > max_side:
        raise WireError(f"frames of {h}x{w} exceed the {max_side}-pixel side limit")
    expected = n * h * w * c
    if len(data) != expected:
        raise WireError(f"frames has {len(data)} bytes; shape {shape} needs {expected}")
    return np.frombuffer(data, dtype=np.uint8).reshape(n, h, w, c).copy()
