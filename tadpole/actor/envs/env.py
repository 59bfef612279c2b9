"""`TadpoleEnv`, a task as a gymnasium env, and `make_env`, which builds one by name."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from tadpole.actor import rendering, textures
from tadpole.actor.envs.dmc import DmControlSim, _build_suite_dm, _build_tadpole_dm
from tadpole.actor.envs.frames import (
    FrameRenderer,
    _apply_render_quality,
    _camera_id,
    _grow_offscreen_buffer,
    _move_cameras,
)
from tadpole.actor.envs.meta_world import MetaWorldSim
from tadpole.actor.envs.sim import Sim
from tadpole.actor.envs.tasks import (
    CameraRef,
    RenderQuality,
    TaskSpec,
    check_noise_range,
    task_spec,
)

rendering.ensure_gl_backend()  # MUJOCO_GL is read when mujoco is first imported

import mujoco  # noqa: E402

# --- the gymnasium env ----------------------------------------------------------------------


class TadpoleEnv(gym.Env[np.ndarray, np.ndarray]):
    """A TADPoLe task as a gymnasium env: flat float32 state, actions in [-1, 1], reward frames."""

    metadata = {"render_modes": ["rgb_array"]}
    render_mode = "rgb_array"

    def __init__(
        self,
        task_spec: TaskSpec,
        sim: Sim,
        *,
        seed: int,
        cameras: Sequence[CameraRef],
        render_quality: RenderQuality,
    ) -> None:
        """Wraps ``sim`` for ``task_spec``; ``cameras`` are the views of ``render_views()``."""
        self.task_spec = task_spec
        self.sim = sim
        self.render_quality = render_quality
        height, width = task_spec.render_size
        _apply_render_quality(sim.model, render_quality)
        _grow_offscreen_buffer(sim.model, height, width)
        _move_cameras(sim.model, task_spec.moved_cameras)
        self.camera = _camera_id(sim.model, task_spec.camera)
        self.cameras = tuple(_camera_id(sim.model, c) for c in cameras)
        flipped = frozenset(
            _camera_id(sim.model, c)
            for c in task_spec.flipped_cameras
            if mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_CAMERA, c) >= 0
        )
        self._renderer = FrameRenderer(sim.model, height, width, flipped)
        self.episode_steps = (
            task_spec.episode_steps if task_spec.episode_steps is not None else sim.episode_steps
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (sim.action_dim,), np.float32, seed=seed)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (sim.obs_dim,), np.float32)
        self.metadata = {
            "render_modes": ["rgb_array"],
            "render_fps": round(1.0 / (sim.dt * task_spec.action_repeat)),
        }
        self._sim_steps = 0
        self.sky = "the task's own"
        """Which sky the scene has (`make_env` sets it: procedural, or a file and its hash)."""
        self._needs_reset = True

    @property
    def default_prompt(self) -> str:
        """The task's default text prompt."""
        return self.task_spec.prompt

    @property
    def action_repeat(self) -> int:
        """Simulator control steps per agent step."""
        return self.task_spec.action_repeat

    @property
    def max_episode_steps(self) -> int:
        """Agent steps per episode (the last one may repeat its action fewer times)."""
        return math.ceil(self.episode_steps / self.task_spec.action_repeat)

    @property
    def noise_range(self) -> tuple[int, int]:
        """Noise-level range [low, high) of the diffusion timestep the frames are scored at."""
        return self.task_spec.noise_range

    @property
    def success_bonus(self) -> float:
        """Weight of ``info["success"]`` in the actor's reward (2.0 for Meta-World, else 0.0)."""
        return self.task_spec.success_bonus

    @property
    def sim_steps(self) -> int:
        """Simulator control steps taken in the current episode."""
        return self._sim_steps

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Starts an episode; a ``seed`` re-seeds the task (Meta-World: its placement sequence)."""
        super().reset(seed=seed)
        obs = self.sim.reset(seed)
        self._sim_steps = 0
        self._needs_reset = False
        return obs.astype(np.float32), {"sim_steps": 0}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Repeats ``action`` (clipped to [-1, 1]) ``action_repeat`` times; reward is the task's."""
        if self._needs_reset:
            raise RuntimeError("call reset() before step(): the episode has not started or ended")
        action = np.asarray(action, dtype=np.float64)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action shape {action.shape} != {self.action_space.shape}")
        action = np.clip(action, -1.0, 1.0)
        gt_reward = 0.0
        for _ in range(self.task_spec.action_repeat):
            out = self.sim.step(action)
            self._sim_steps += 1
            gt_reward += out.reward
            if out.ended or self._sim_steps >= self.episode_steps:
                break
        terminated = out.terminal
        truncated = not terminated and (out.ended or self._sim_steps >= self.episode_steps)
        self._needs_reset = terminated or truncated
        info: dict[str, Any] = {"gt_reward": gt_reward, "sim_steps": self._sim_steps}
        if out.success is not None:
            info["success"] = out.success  # at the last repeated step
        return out.obs.astype(np.float32), gt_reward, terminated, truncated, info

    def render(self) -> np.ndarray:  # type: ignore[override]
        """Returns the (H, W, 3) uint8 reward frame from the reward camera."""
        return self._renderer.render(self.sim.data, self.camera)

    def render_views(self) -> np.ndarray:
        """Returns the (V, H, W, 3) uint8 frames from each of ``cameras``, in order."""
        return np.stack([self._renderer.render(self.sim.data, c) for c in self.cameras])

    def close(self) -> None:
        """Frees the renderer and the simulator."""
        self._renderer.close()
        self.sim.close()


def make_env(
    name: str,
    *,
    seed: int = 0,
    render_size: int | tuple[int, int] | None = None,
    camera: CameraRef | None = None,
    cameras: Sequence[CameraRef] | None = None,
    action_repeat: int | None = None,
    render_quality: RenderQuality = "paper",
    texture_cache_dir: Path | None = None,
    noise_range: tuple[int, int] | None = None,
    sky: str | Path | None = None,
) -> TadpoleEnv:
    """Returns the task ``name`` (see ``list_tasks()``) as a gymnasium env.

    ``render_size`` (int or (height, width)), ``camera`` (the reward camera of ``render()``) and
    ``action_repeat`` override the task's defaults. ``cameras`` lists the views of
    ``render_views()`` (default: just the reward camera). ``render_quality="fast"`` turns off
    multisampling, shadows and reflections for CPU rendering; "paper" keeps the paper's look.
    ``noise_range`` overrides the task's noise-level range [low, high) (``env.noise_range``).
    ``sky`` is a skybox PNG for the Humanoid and Dog scenes in place of the procedural sky
    (e.g. the authors' custom_envs/common_assets/skybox.png); ``env.sky`` says which is in use.
    """
    spec = task_spec(name)
    if render_quality not in ("paper", "fast"):
        raise ValueError(f"render_quality must be 'paper' or 'fast', got {render_quality!r}")
    overrides: dict[str, Any] = {}
    if render_size is not None:
        size = (render_size, render_size) if isinstance(render_size, int) else tuple(render_size)
        if len(size) != 2 or not all(isinstance(s, int) and s > 0 for s in size):
            raise ValueError(f"render_size must be a positive int or (height, width), got {size}")
        overrides["render_size"] = size
    if camera is not None:
        overrides["camera"] = camera
    if action_repeat is not None:
        if (
            isinstance(action_repeat, bool)
            or not isinstance(action_repeat, int)
            or action_repeat < 1
        ):
            raise ValueError(f"action_repeat must be a positive int, got {action_repeat!r}")
        overrides["action_repeat"] = action_repeat
    if noise_range is not None:
        overrides["noise_range"] = check_noise_range(noise_range)
    spec = dataclasses.replace(spec, **overrides)
    if cameras is not None and len(cameras) == 0:
        raise ValueError("cameras must name at least one camera")
    if sky is not None and spec.family != "tadpole":
        raise ValueError(f"a sky image is for the Humanoid and Dog scenes; {name} has its own")
    sky_png = None if sky is None else textures.read_sky(sky)

    sim: Sim
    if spec.family == "metaworld":
        assert spec.episode_steps is not None
        sim = MetaWorldSim(spec.task, seed, spec.episode_steps)
    elif spec.family == "tadpole":
        sim = DmControlSim(_build_tadpole_dm(spec, seed, texture_cache_dir, sky_png))
    else:
        sim = DmControlSim(_build_suite_dm(spec, seed))
    views = tuple(cameras) if cameras is not None else (spec.camera,)
    try:
        env = TadpoleEnv(spec, sim, seed=seed, cameras=views, render_quality=render_quality)
    except Exception:
        sim.close()
        raise
    env.sky = textures.sky_description(sky) if spec.family == "tadpole" else "the task's own"
    return env
