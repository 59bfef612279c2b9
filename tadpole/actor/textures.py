"""Procedural grass and sky textures for the TADPoLe dm_control scenes.

The paper renders Humanoid and Dog on green grass under a blue sky. The project ships no image
assets: both textures are made here from a fixed seed on first use and cached as PNG files, so
every actor process (and every machine) renders the same scene.
"""

from __future__ import annotations

import functools
import hashlib
import io
import os
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PIL import Image

#: Bump when the generators change, so stale cache files are not reused.
TEXTURE_VERSION = 2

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

# Sky colours (0..1 RGB), after a photographic daytime sky: deep blue at the zenith, brightening
# to a hazy near-white at the horizon, a sun glow on one side, white cumulus clouds with grey
# bases, and a muted green-grey below the horizon (only visible past the far edge of the floor).
_ZENITH = np.array([0.16, 0.36, 0.74])
_HORIZON = np.array([0.74, 0.85, 0.95])
_GROUND = np.array([0.33, 0.42, 0.28])
_SUN_GLOW = np.array([1.00, 0.97, 0.88])
_CLOUD_LIT = np.array([0.97, 0.97, 0.98])
_CLOUD_BASE = np.array([0.66, 0.69, 0.76])
_SUN_AZIMUTH = np.deg2rad(110.0)  # from +x towards +y: off to the side of the reward cameras
_SUN_ELEVATION = np.deg2rad(38.0)
_CLOUD_COVER = 0.42  # fraction of the sky (overhead) under cloud

# Skybox face directions in MuJoCo's world frame (z up), measured by rendering a coded skybox: a
# face pixel at column a and row b (both in [-1, 1], left to right and top to bottom) looks along
# centre + a * right + b * down.
_FACE_AXES = {
    "U": ((0, 0, 1), (1, 0, 0), (0, -1, 0)),
    "L": ((-1, 0, 0), (0, -1, 0), (0, 0, -1)),
    "F": ((0, -1, 0), (1, 0, 0), (0, 0, -1)),
    "R": ((1, 0, 0), (0, 1, 0), (0, 0, -1)),
    "B": ((0, 1, 0), (-1, 0, 0), (0, 0, -1)),
    "D": ((0, 0, -1), (1, 0, 0), (0, 1, 0)),
}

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


def _face_directions(face: int, axes: tuple[tuple[int, ...], ...]) -> np.ndarray:
    """Returns the (face, face, 3) unit view directions of one skybox face's pixels."""
    centre, right, down = (np.asarray(a, dtype=float) for a in axes)
    c = (np.arange(face) + 0.5) / face * 2.0 - 1.0
    a, b = np.meshgrid(c, c)  # (face, face): column, row
    d = centre + a[..., None] * right + b[..., None] * down  # (face, face, 3)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _cloud_field(rng: np.random.Generator, p: np.ndarray) -> np.ndarray:
    """Returns fractal noise (zero mean, unit-ish std) at points p (..., 2) of the cloud layer."""
    field = np.zeros(p.shape[:-1])
    for octave in range(5):
        freq, amp = 1.6 * 2.0**octave, 0.55**octave
        for _ in range(7):
            angle, phase = rng.uniform(0, 2 * np.pi, size=2)
            w = freq * rng.uniform(0.7, 1.3) * np.array([np.cos(angle), np.sin(angle)])
            field += amp * np.cos(p @ w + phase)
    return field / np.sqrt(7 * sum(0.55 ** (2 * o) for o in range(5)) / 2)


def _sky_colour(d: np.ndarray, seed: int) -> np.ndarray:
    """Returns (..., 3) sky colours for unit view directions d (..., 3), z up."""
    s = d[..., 2:3]  # sine of the elevation
    up = np.clip(s, 0.0, 1.0)
    sky = _HORIZON + up**0.45 * (_ZENITH - _HORIZON)  # bright haze low, deep blue high
    sun = np.array(
        [
            np.cos(_SUN_ELEVATION) * np.cos(_SUN_AZIMUTH),
            np.cos(_SUN_ELEVATION) * np.sin(_SUN_AZIMUTH),
            np.sin(_SUN_ELEVATION),
        ]
    )
    cos_sun = np.clip(d @ sun, -1.0, 1.0)[..., None]
    glow = 0.55 * np.exp((cos_sun - 1.0) / 0.06) + 0.25 * np.exp((cos_sun - 1.0) / 0.6)
    sky = sky + glow * (_SUN_GLOW - sky)
    # Clouds on a flat layer overhead: perspective makes them smaller and denser to the horizon.
    rng = np.random.default_rng(seed)
    height = np.maximum(s, 0.0) + 0.06
    layer = d[..., :2] / height  # (..., 2): where the view ray meets the cloud layer
    noise = _cloud_field(rng, layer)
    detail = _cloud_field(rng, layer * 3.1)
    threshold = np.quantile(noise, 1.0 - _CLOUD_COVER)
    density = np.clip((noise - threshold) * 0.9 + 0.15 * detail, 0.0, 1.0)[..., None]
    fade = np.clip(s / 0.04, 0.0, 1.0) * (1.0 - 0.55 * np.exp(-np.maximum(s, 0.0) / 0.12))
    shade = np.clip(0.35 + 0.8 * (noise[..., None] - threshold), 0.0, 1.0)  # thick: lit tops
    cloud = _CLOUD_BASE + shade * (_CLOUD_LIT - _CLOUD_BASE)
    cloud = cloud + 0.5 * glow * (_SUN_GLOW - cloud)
    alpha = np.clip(density * 1.6, 0.0, 1.0) * fade
    sky = sky + alpha * (cloud - sky)
    down = np.clip(-s * 8.0, 0.0, 1.0)  # quick fade to the ground colour below the horizon
    return sky + down * (_GROUND - sky)


def make_sky(face: int = SKY_FACE, seed: int = _SEED) -> np.ndarray:
    """Returns a (3 face, 4 face, 3) uint8 skybox in ``SKY_GRIDLAYOUT``: blue sky, sun, clouds."""
    cells = {"U": (0, 1), "L": (1, 0), "F": (1, 1), "R": (1, 2), "B": (1, 3), "D": (2, 1)}
    dirs = np.stack([_face_directions(face, _FACE_AXES[f]) for f in cells])  # (6, face, face, 3)
    colours = _sky_colour(dirs, seed)  # one field over the whole sphere: no seams at the edges
    grid = np.zeros((3 * face, 4 * face, 3))  # (rows, cols, 3)
    for colour, (row, col) in zip(colours, cells.values(), strict=True):
        grid[row * face : (row + 1) * face, col * face : (col + 1) * face] = colour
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


USER_SKY_FILE = "tadpole-sky-user.png"
"""The asset name a user's sky image is given in the model."""

PROCEDURAL_SKY = f"procedural v{TEXTURE_VERSION}"
"""What `sky_description` says of the shipped sky."""


def read_sky(path: str | Path) -> bytes:
    """A user's skybox PNG: a 4 x 3 grid of square cube faces in ``SKY_GRIDLAYOUT`` (as the
    authors' custom_envs/common_assets/skybox.png); ValueError saying what is wrong."""
    file = Path(path)
    try:
        data = file.read_bytes()
    except OSError as e:
        raise ValueError(f"sky image {file}: {e.strerror or e}") from None
    if not data.startswith(b"\x89PNG\r\n\x1a\n"):
        raise ValueError(f"sky image {file} is not a PNG file")
    with Image.open(io.BytesIO(data)) as image:
        width, height = image.size
    if width * 3 != height * 4:
        raise ValueError(
            f"sky image {file} is {width}x{height}; a skybox is 4 x 3 square faces "
            f"(width:height 4:3, e.g. 4096x3072), laid out {SKY_GRIDLAYOUT}"
        )
    return data


def sky_description(path: str | Path | None) -> str:
    """Which sky a scene has, for banners and run.json: the procedural one or the file."""
    if path is None:
        return PROCEDURAL_SKY
    digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()[:12]
    return f"file {Path(path).resolve()} (sha256 {digest})"


@functools.lru_cache(maxsize=4)
def texture_assets(cache_dir: Path | None = None) -> dict[str, bytes]:
    """Returns ``{GRASS_FILE: png, SKY_FILE: png}``, made on first use, cached in ``cache_dir``."""
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    return {
        GRASS_FILE: _cached_png(folder / GRASS_FILE, make_grass),
        SKY_FILE: _cached_png(folder / SKY_FILE, make_sky),
    }
