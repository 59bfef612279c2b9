"""Headless OpenGL backend choice for MuJoCo rendering.

MuJoCo (and dm_control, and gymnasium's MuJoCo renderer) read ``MUJOCO_GL`` once, when they are
first imported, so the choice has to be made before any of them is. ``ensure_gl_backend()`` keeps a
value the user has set; otherwise it probes each candidate in a child process (a failed probe
cannot poison this process) and exports the first that renders a frame.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from collections.abc import Sequence
from typing import Literal

GLBackend = Literal["egl", "osmesa"]

#: Backends tried, in order, when ``MUJOCO_GL`` is unset.
DEFAULT_CANDIDATES: tuple[GLBackend, ...] = ("egl", "osmesa")

#: How long one probe may take (a cold Mesa start can take a few seconds).
PROBE_TIMEOUT_S = 60.0

# Renders one 8x8 frame of a one-geom model: proves the backend works end to end, driver included.
_PROBE_FAILED = "tadpole-gl-probe-failed: "
_PROBE_SCRIPT = f"""
import sys
try:
    import mujoco
    xml = "<mujoco><worldbody><geom size='1'/></worldbody></mujoco>"
    model = mujoco.MjModel.from_xml_string(xml)
    renderer = mujoco.Renderer(model, 8, 8)
    renderer.update_scene(mujoco.MjData(model))
    renderer.render()
    renderer.close()
except Exception as e:
    reason = type(e).__name__ + ": " + " ".join(str(e).split())
    print("{_PROBE_FAILED}" + reason, file=sys.stderr)
    sys.exit(1)
"""

_FIX_HINT = (
    "Install a headless GL stack, e.g. `apt-get install -y libegl1 libgl1-mesa-dri` for EGL "
    "(Mesa's software renderer works without a GPU) or `apt-get install -y libosmesa6` for "
    "OSMesa, or set MUJOCO_GL yourself (e.g. MUJOCO_GL=glfw with a display)."
)

_LIBRARIES_READING_MUJOCO_GL = ("mujoco", "dm_control", "gymnasium.envs.mujoco")

_chosen: str | None = None


def probe_gl_backend(backend: str, timeout_s: float = PROBE_TIMEOUT_S) -> str | None:
    """Renders a frame with ``MUJOCO_GL=backend`` in a child process; None if it works, else why."""
    env = dict(os.environ, MUJOCO_GL=backend)  # a PYOPENGL_PLATFORM of the user's must match
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _PROBE_SCRIPT],
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout_s,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return f"probe timed out after {timeout_s:.0f} s"
    if proc.returncode == 0:
        return None
    for line in proc.stderr.splitlines():
        if line.startswith(_PROBE_FAILED):
            return line[len(_PROBE_FAILED) :]
    if proc.returncode < 0:
        return f"probe crashed with signal {-proc.returncode}"
    return f"probe exited with status {proc.returncode}"


def ensure_gl_backend(candidates: Sequence[str] = DEFAULT_CANDIDATES) -> str:
    """Returns the MuJoCo GL backend, choosing and exporting one if ``MUJOCO_GL`` is unset."""
    global _chosen
    preset = os.environ.get("MUJOCO_GL")
    if preset:
        return preset
    if _chosen is not None:  # chosen earlier, then unset by someone: choose the same again
        os.environ["MUJOCO_GL"] = _chosen
        return _chosen
    imported = [name for name in _LIBRARIES_READING_MUJOCO_GL if name in sys.modules]
    if imported:
        warnings.warn(
            f"{', '.join(imported)} was imported before MUJOCO_GL was chosen; the choice may not "
            "take effect. Import tadpole.actor.envs (or call ensure_gl_backend()) first.",
            RuntimeWarning,
            stacklevel=2,
        )
    failures = []
    for backend in candidates:
        reason = probe_gl_backend(backend)
        if reason is None:
            os.environ["MUJOCO_GL"] = backend
            _chosen = backend
            return backend
        failures.append(f"MUJOCO_GL={backend}: {reason}")
    raise RuntimeError(
        "No headless OpenGL backend works for MuJoCo rendering ("
        + "; ".join(failures)
        + "). "
        + _FIX_HINT
    )
