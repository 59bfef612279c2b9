"""Evaluation videos: uint8 frames -> an H.264 mp4, encoded by the ffmpeg that imageio-ffmpeg
bundles.

ffmpeg is started directly, in its own session (so a Ctrl-C meant for the actor does not kill
it mid-file), and without a `preexec_fn`. That matters: a `preexec_fn` (imageio's writer uses
one) forces a full fork() that runs gRPC's fork handlers, and with gRPC threads live those
have been seen to close a file descriptor of the parent (a broken pipe to ffmpeg, an epoll
error). Without it Python spawns with vfork, and no fork handler runs.

H.264 in yuv420p wants even sides, so odd frames are padded by one edge row or column rather
than resized: the video shows exactly the pixels the reward server scored.

`--explain-videos`: `FrameExplainer` asks the reward server (its Explain RPC, one request per
frame) why each frame scored as it did, and `beside` puts `tadpole explain`'s strip to the
right of the frame (written as a second video: the plain one stays what was scored).
"""

from __future__ import annotations

import os
import subprocess
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

_TIMEOUT_S = 300.0


def _even(frames: np.ndarray) -> np.ndarray:
    """Pads (T, H, W, 3) frames to even H and W by repeating the last row/column."""
    pad_h, pad_w = frames.shape[1] % 2, frames.shape[2] % 2
    if not (pad_h or pad_w):
        return frames
    return np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")


def write_mp4(path: str | Path, frames: Sequence[np.ndarray] | np.ndarray, fps: int) -> Path:
    """Writes (T, H, W, 3) uint8 frames to `path` as an mp4; written whole or not at all."""
    from imageio_ffmpeg import get_ffmpeg_exe

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or not len(frames):
        raise ValueError(f"frames must be (T, H, W, 3) uint8 with T >= 1, got {frames.shape}")
    if fps < 1:
        raise ValueError(f"fps must be at least 1, got {fps}")
    frames = np.ascontiguousarray(_even(frames))
    _, height, width, _ = frames.shape
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.mp4")
    cmd = [
        get_ffmpeg_exe(),
        "-y",
        "-loglevel",
        "error",
        "-f",
        "rawvideo",
        "-pix_fmt",
        "rgb24",
        "-s",
        f"{width}x{height}",
        "-r",
        str(fps),
        "-i",
        "-",
        "-an",
        "-c:v",
        "libx264",
        "-pix_fmt",
        "yuv420p",
        "-crf",
        "18",
        str(tmp),
    ]
    try:
        proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True
        )
        _, err = proc.communicate(frames.tobytes(), timeout=_TIMEOUT_S)
        if proc.returncode != 0:
            reason = " ".join(err.decode(errors="replace").split())[-300:]
            raise RuntimeError(f"ffmpeg exited with {proc.returncode}: {reason}")
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def beside(frame: np.ndarray, strip: np.ndarray) -> np.ndarray:
    """(max(H, h), W + w, 3) uint8: the (H, W, 3) frame, its (h, w, 3) strip to its right, on
    white."""
    height = max(frame.shape[0], strip.shape[0])
    out = np.full((height, frame.shape[1] + strip.shape[1], 3), 255, np.uint8)
    out[: frame.shape[0], : frame.shape[1]] = frame
    out[: strip.shape[0], frame.shape[1] :] = strip
    return out


def episode_noise_level(timestep_seed: int, noise_range: tuple[int, int]) -> int:
    """The noise level t an episode's frames were scored at (its timestep seed's draw)."""
    from tadpole.server.scorer import draw_timesteps

    return int(draw_timesteps(timestep_seed, noise_range, 1)[0])


class FrameExplainer:
    """Each evaluation frame with its explanation strip beside it, from the reward server's
    Explain RPC on the client the actor scores with (its token and TLS), retried by the
    actor's `Retrier`."""

    def __init__(
        self, client: Any, retrier: Any, prompt: str, timeout_s: float, stop: threading.Event
    ) -> None:
        if not hasattr(client, "stub"):
            raise ValueError("--explain-videos needs the reward server's client (Explain RPC)")
        self._client, self._retrier, self._stop = client, retrier, stop
        self._prompt, self._timeout_s = prompt, timeout_s

    def __call__(self, frame: np.ndarray, seed: int, level: int) -> np.ndarray:
        """One (H, W, 3) frame, explained at noise level `level` with `seed`, and its strip."""
        from tadpole.explain import explain_request, strip
        from tadpole.server.explain import decode_explanation

        request = explain_request(frame, self._prompt, [level], seed)
        response = self._retrier.call(
            "explain",
            lambda: self._client.stub.Explain(
                request, timeout=self._timeout_s, metadata=self._client.metadata
            ),
            self._stop,
        )
        cell = response.explanations[0]
        arrays = decode_explanation(cell, response.resolution)
        label = {"t": cell.noise_level, "synthetic": response.synthetic}
        return beside(frame, np.asarray(strip(frame, arrays, label).convert("RGB")))
