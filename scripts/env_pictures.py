"""Pictures of the environments for docs/: Meta-World from the authors' camera, and our sky.

- PREFIX-metaworld.png: one reward frame (448x448, paper quality, after reset) of each of the
  12 Meta-World tasks, from corner2 moved to the authors' pose, as a 4 x 3 contact sheet.
- PREFIX-sky.png: the procedural skybox (its side faces as a panorama, the horizon in the
  middle) above the humanoid's and the dog's camera-0 frames.

    python scripts/env_pictures.py [--out docs/envs] [--seed 0]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from tadpole.actor import envs, textures

METAWORLD = [name for name in envs.TASKS if name.startswith("mw-")]


def labelled(frame: np.ndarray, label: str, side: int) -> Image.Image:
    """The frame scaled to side x side with its label on a dark band at the top."""
    image = Image.fromarray(frame).resize((side, side), Image.Resampling.BILINEAR)
    draw = ImageDraw.Draw(image)
    draw.rectangle((0, 0, side, 14), fill=(0, 0, 0))
    draw.text((4, 2), label, fill=(255, 255, 255))
    return image


def grid(images: list[Image.Image], cols: int) -> Image.Image:
    """Tiles equal-sized images, row by row."""
    w, h = images[0].size
    rows = -(-len(images) // cols)
    sheet = Image.new("RGB", (cols * w, rows * h), (255, 255, 255))
    for k, image in enumerate(images):
        sheet.paste(image, ((k % cols) * w, (k // cols) * h))
    return sheet


def metaworld_sheet(seed: int) -> Image.Image:
    """The 12 tasks' first frames from the authors' camera pose, 4 x 3."""
    tiles = []
    for name in METAWORLD:
        env = envs.make_env(name, seed=seed)
        try:
            env.reset()
            tiles.append(labelled(env.render(), f"{name}: {env.default_prompt}", 320))
        finally:
            env.close()
    return grid(tiles, 4)


def sky_sheet() -> Image.Image:
    """The skybox's four side faces as a panorama, over humanoid and dog camera-0 frames."""
    face = textures.SKY_FACE
    sky = textures.make_sky()  # (3 face, 4 face, 3)
    panorama = Image.fromarray(sky[face : 2 * face])  # L F R B: the full horizon
    frames = []
    for name in ("humanoid-walk", "dog-stand"):
        env = envs.make_env(name)
        try:
            env.reset()
            frames.append(labelled(env.render(), f"{name}, camera 0", 2 * face))
        finally:
            env.close()
    sheet = Image.new("RGB", (4 * face, 3 * face), (255, 255, 255))
    sheet.paste(panorama, (0, 0))
    sheet.paste(frames[0], (0, face))
    sheet.paste(frames[1], (2 * face, face))
    return sheet


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("docs/envs"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for suffix, sheet in (("metaworld", metaworld_sheet(args.seed)), ("sky", sky_sheet())):
        path = args.out.parent / f"{args.out.name}-{suffix}.png"
        sheet.save(path, optimize=True)
        print(f"wrote {path} ({sheet.size[0]}x{sheet.size[1]})")


if __name__ == "__main__":
    main()
