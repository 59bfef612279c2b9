"""Rendering a simulator's frames: render quality, offscreen buffer, moved and flipped cameras,
and the `FrameRenderer`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tadpole.actor import rendering
from tadpole.actor.envs.tasks import CameraRef, RenderQuality

rendering.ensure_gl_backend()  # MUJOCO_GL is read when mujoco is first imported

import mujoco  # noqa: E402

# --- rendering ------------------------------------------------------------------------------


def _apply_render_quality(model: mujoco.MjModel, quality: RenderQuality) -> None:
    """Keeps the paper's look, or turns off multisampling, shadows and reflections for CPU speed."""
    if quality == "fast":
        model.vis.quality.offsamples = 0
        model.vis.quality.shadowsize = 0
        model.mat_reflectance[:] = 0.0


def _grow_offscreen_buffer(model: mujoco.MjModel, height: int, width: int) -> None:
    """Raises the model's offscreen buffer (visual/global offwidth, offheight) to fit the frames."""
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)


def _move_cameras(
    model: mujoco.MjModel, moves: Sequence[tuple[str, tuple[float, float, float]]]
) -> None:
    """Moves each named camera the model has to its new position; orientations are kept."""
    for name, pos in moves:
        cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if cam >= 0:
            model.cam_pos[cam] = pos


def _camera_id(model: mujoco.MjModel, camera: CameraRef) -> int:
    """Returns the id of a camera given by name or id (-1: MuJoCo's free camera)."""
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
    if isinstance(camera, str):
        cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam < 0:
            raise ValueError(f"unknown camera {camera!r}; this task has cameras {names}")
        return cam
    if isinstance(camera, bool) or not isinstance(camera, int | np.integer):
        raise ValueError(f"camera must be a name or an integer id, got {camera!r}")
    if not -1 <= camera < model.ncam:
        raise ValueError(f"camera id {camera} out of range; this task has cameras {names}")
    return int(camera)


class FrameRenderer:
    """Offscreen renderer of one model at one size; frames from flipped cameras come out upright."""

    def __init__(
        self, model: mujoco.MjModel, height: int, width: int, flipped: frozenset[int]
    ) -> None:
        """Prepares to render ``model`` at (height, width); the GL context is made on first use."""
        self._model = model
        self._height = height
        self._width = width
        self._flipped = flipped
        self._renderer: mujoco.Renderer | None = None

    def render(self, data: mujoco.MjData, camera: int) -> np.ndarray:
        """Returns the (H, W, 3) uint8 frame of ``data`` seen from camera id ``camera``."""
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self._model, self._height, self._width)
        self._renderer.update_scene(data, camera=camera)
        frame = self._renderer.render()  # (H, W, 3), a fresh array
        return np.ascontiguousarray(frame[::-1]) if camera in self._flipped else frame

    def close(self) -> None:
        """Frees the GL context."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
