"""Procedural grass and sky textures for the TADPoLe dm_control scenes.

The paper renders Humanoid and Dog on green grass under a blue sky. The project ships no image
assets: both textures are made here from a fixed seed on first use and cached as PNG files, so
every actor process (and every machine) renders the same scene.
"""

from __future__ import annotations

import functools
import io
import os
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PIL import Image

#: Bump when the generators change, so stale cache files are not reused.
TEXTURE_VERSION = 1

#: Side of the square, seamlessly tiling grass texture, in pixels.
GRASS_SIZE = 1024

#: Side of one skybox cube face, in pixels (the PNG holds a 3 x 4 grid of faces).
SKY_FACE = 256

#: MuJoCo ``gridlayout`` of the skybox PNG: rows of 4 cells, Up / Left Front Right Back / Down.
SKY_GRIDSIZE = "3 4"
SKY_GRIDLAYOUT = ".U..LFRB.D.."

GRASS_FILE = f"tadpole-grass-v{TEXTURE_VERSION}.png"
SKY_FILE = f"tadpole-sky-v{TEXTURE_VERSION}.png"

_SEED = 20240617  # fixed: the textures are part of the environment definition

# Sky colours (linear 0..1 RGB): deep blue at the zenith, pale blue at the horizon, and a muted
# green-grey below it (only visible past the far edge of the floor).
_ZENITH = np.array([0.20, 0.42, 0.82])
_HORIZON = np.array([0.68, 0.82, 0.96])
_GROUND = np.array([0.33, 0.42, 0.28])

# Grass colours: dark and light blades, and a dry yellow-green for sparse patches.
_GRASS_DARK = np.array([0.10, 0.27, 0.05])
_GRASS_LIGHT = np.array([0.36, 0.60, 0.16])
_GRASS_DRY = np.array([0.52, 0.58, 0.22])


def default_cache_dir() -> Path:
    """Returns the texture cache: ``$XDG_CACHE_HOME/tadpole/textures`` (``~/.cache/...``)."""
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(root) / "tadpole" / "textures"


def _periodic_noise(rng: np.random.Generator, size: int, beta: float, cutoff: float) -> np.ndarray:
    """Returns (size, size) noise with a 1/f^beta spectrum up to ``cutoff``; it tiles seamlessly."""
    white = rng.standard_normal((size, size))
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    f = np.sqrt(fx**2 + fy**2)
    f[0, 0] = 1.0
    amplitude = f ** (-beta / 2) * np.exp(-((f / cutoff) ** 2))
    amplitude[0, 0] = 0.0
    field = np.fft.irfft2(np.fft.rfft2(white) * amplitude, s=(size, size))  # (size, size)
    return (field - field.mean()) / (field.std() + 1e-12)


def make_grass(size: int = GRASS_SIZE, seed: int = _SEED) -> np.ndarray:
    """Returns a (size, size, 3) uint8 grass texture that tiles seamlessly."""
    rng = np.random.default_rng(seed)
    patches = _periodic_noise(rng, size, beta=3.0, cutoff=0.02)  # metre-scale light/dark patches
    tufts = _periodic_noise(rng, size, beta=1.5, cutoff=0.15)  # clumps of blades
    blades = _periodic_noise(rng, size, beta=0.0, cutoff=0.45)  # single blades (fine grain)
    dry = _periodic_noise(rng, size, beta=3.0, cutoff=0.03)  # sparse dry areas
    shade = 0.5 + 0.18 * patches + 0.16 * tufts + 0.16 * blades
    shade = np.clip(shade, 0.0, 1.0)[..., None]  # (size, size, 1)
    rgb = _GRASS_DARK + shade * (_GRASS_LIGHT - _GRASS_DARK)  # (size, size, 3)
    dryness = np.clip((dry - 1.2) * 0.5, 0.0, 0.35)[..., None]
    rgb = rgb + dryness * (_GRASS_DRY - rgb)
    return (np.clip(rgb, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)


def _sky_colour(elevation_sin: np.ndarray) -> np.ndarray:
    """Returns (..., 3) sky colours for the sine of the elevation of each view direction."""
    s = elevation_sin[..., None]
    up = np.clip(s, 0.0, 1.0) ** 0.6
    sky = _HORIZON + up * (_ZENITH - _HORIZON)
    down = np.clip(-s * 8.0, 0.0, 1.0)  # quick fade to the ground colour below the horizon
    return sky + down * (_GROUND - sky)


def make_sky(face: int = SKY_FACE) -> np.ndarray:
    """Returns a (3 face, 4 face, 3) uint8 skybox in ``SKY_GRIDLAYOUT``: zenith-to-horizon blue."""
    # Pixel centres on a face, in [-1, 1]; v grows towards the top row.
    c = (np.arange(face) + 0.5) / face * 2.0 - 1.0
    u, v = np.meshgrid(c, -c)  # (face, face) each
    norm = np.sqrt(1.0 + u**2 + v**2)
    side = _sky_colour(v / norm)  # side faces: elevation from the row
    top = _sky_colour(1.0 / norm)  # up face: radially symmetric, so its orientation is moot
    bottom = _sky_colour(-1.0 / norm)
    grid = np.zeros((3 * face, 4 * face, 3))  # (rows, cols, 3)
    grid[0:face, face : 2 * face] = top
    for col in range(4):
        grid[face : 2 * face, col * face : (col + 1) * face] = side
    grid[2 * face : 3 * face, face : 2 * face] = bottom
    return (np.clip(grid, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)


def _png_bytes(image: np.ndarray) -> bytes:
    """Encodes an (H, W, 3) uint8 image as PNG."""
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return buf.getvalue()


def _cached_png(path: Path, make: Callable[[], np.ndarray]) -> bytes:
    """Returns the PNG at ``path``, making and writing it (atomically) first if it is missing."""
    try:
        return path.read_bytes()
    except FileNotFoundError:
        pass
    data = _png_bytes(make())
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)  # a shared cache: readable by every user's actors
        os.replace(tmp, path)  # concurrent actors may race here; every writer writes the same bytes
    except OSError as e:
        warnings.warn(f"could not cache texture {path}: {e}; using it from memory", stacklevel=3)
    return data


@functools.lru_cache(maxsize=4)
def texture_assets(cache_dir: Path | None = None) -> dict[str, bytes]:
    """Returns ``{GRASS_FILE: png, SKY_FILE: png}``, made on first use, cached in ``cache_dir``."""
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    return {
        GRASS_FILE: _cached_png(folder / GRASS_FILE, make_grass),
        SKY_FILE: _cached_png(folder / SKY_FILE, make_sky),
    }
