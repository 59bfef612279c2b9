"""dm_control simulators: the paper's Humanoid and Dog scenes (grass, skybox, front camera,
fixed start), the plain suite tasks, and `DmControlSim` behind the `Sim` interface.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from tadpole.actor import rendering, textures
from tadpole.actor.envs.sim import SimStep
from tadpole.actor.envs.tasks import TaskSpec

rendering.ensure_gl_backend()  # MUJOCO_GL is read when mujoco is first imported


# --- dm_control scenes ----------------------------------------------------------------------

_FLOOR_HALF_SIZE = 135  # metres; the authors' floor, grass to the horizon
_GRASS_TILE_M = _FLOOR_HALF_SIZE / 100  # 1.35 m: the authors' texrepeat 100 over the half-size
# Humanoid: in front of the body, tracking the centre of mass and looking back at it.
_HUMANOID_FRONT_CAMERA = {"pos": "3 0 0.2", "xyaxes": "0 1 0 -1 0 5", "mode": "trackcom"}
# The authors' grass material: the texture tinted (0.8, 0.9, 0.8), specular 1, shininess 1, no
# reflection.
_GRASS_MATERIAL = {"rgba": "0.8 0.9 0.8 1", "specular": "1", "shininess": "1", "reflectance": "0"}
# Dog: the suite's y-axis camera, turned slightly (x axis 1 0 0 -> 1 0.1 0), as in the paper.
_DOG_CAMERA_XYAXES = "1 0.1 0 0 0.6 1"
_DOG_AZIMUTH = 4.4  # radians; fixed heading: the dog faces (almost) the camera


def _restyle_scene(root: Any, sky_file: str = textures.SKY_FILE) -> None:
    """Swaps the suite's checker floor and gradient sky for grass and a blue skybox (in place);
    ``sky_file`` names the skybox asset (the procedural one, or a user's image)."""
    from dm_control.utils import xml_tools
    from lxml import etree

    for include in root.findall("include"):
        if include.get("file", "").endswith("skybox.xml"):
            root.remove(include)
    asset = etree.SubElement(root, "asset")
    etree.SubElement(
        asset,
        "texture",
        name="tadpole_sky",
        type="skybox",
        file=sky_file,
        gridsize=textures.SKY_GRIDSIZE,
        gridlayout=textures.SKY_GRIDLAYOUT,
    )
    etree.SubElement(asset, "texture", name="tadpole_grass", type="2d", file=textures.GRASS_FILE)
    repeat = f"{1 / _GRASS_TILE_M:g} {1 / _GRASS_TILE_M:g}"
    etree.SubElement(
        asset,
        "material",
        name="tadpole_grass",
        texture="tadpole_grass",
        texrepeat=repeat,
        texuniform="true",
        **_GRASS_MATERIAL,
    )
    floor = xml_tools.find_element(root, "geom", "floor")
    floor.set("material", "tadpole_grass")
    floor.set("size", f"{_FLOOR_HALF_SIZE} {_FLOOR_HALF_SIZE} 0.1")


def _texture_assets(
    assets: Mapping[str, Any], cache_dir: Path | None, sky: bytes | None = None
) -> dict[str, Any]:
    """Returns the model's assets plus the grass and sky PNGs (and a user's sky image)."""
    extra = {} if sky is None else {textures.USER_SKY_FILE: sky}
    return {**assets, **textures.texture_assets(cache_dir), **extra}


def _sky_file(sky: bytes | None) -> str:
    return textures.SKY_FILE if sky is None else textures.USER_SKY_FILE


def _humanoid_xml(xml: str | bytes, sky: bytes | None = None) -> bytes:
    """Returns the humanoid MJCF with the TADPoLe scene and the front camera as camera 0."""
    from dm_control.utils import xml_tools
    from lxml import etree

    root = etree.XML(xml if isinstance(xml, bytes) else xml.encode(), etree.XMLParser())
    _restyle_scene(root, _sky_file(sky))
    torso = xml_tools.find_element(root, "body", "torso")
    back = xml_tools.find_element(root, "camera", "back")
    front = etree.Element("camera", name="front", **_HUMANOID_FRONT_CAMERA)
    torso.insert(torso.index(back), front)  # first camera in the tree: id 0
    return etree.tostring(root)


def _dog_xml(xml: str | bytes, sky: bytes | None = None) -> bytes:
    """Returns the dog MJCF with the TADPoLe scene and the re-aimed y-axis camera (camera 0)."""
    from dm_control.utils import xml_tools
    from lxml import etree

    root = etree.XML(xml if isinstance(xml, bytes) else xml.encode(), etree.XMLParser())
    _restyle_scene(root, _sky_file(sky))
    xml_tools.find_element(root, "camera", "y-axis").set("xyaxes", _DOG_CAMERA_XYAXES)
    return etree.tostring(root)


@functools.cache
def _fixed_pose_humanoid_cls() -> type:
    """Returns the suite Humanoid task with its joint randomisation removed."""
    from dm_control.suite import base, humanoid

    class FixedPoseHumanoid(humanoid.Humanoid):
        """Humanoid task that starts every episode from the model's default pose, at rest."""

        def initialize_episode(self, physics: Any) -> None:
            """Keeps the reset pose (qpos0: upright, feet 0.24 m up, at rest): no randomisation."""
            base.Task.initialize_episode(self, physics)

    return FixedPoseHumanoid


@functools.cache
def _fixed_start_dog_cls(parent: type) -> type:
    """Returns the suite dog task ``parent`` with a fixed heading, at rest, muscles relaxed."""

    class FixedStartDog(parent):  # type: ignore[valid-type, misc]
        """Dog task with a fixed start: fixed azimuth, zero root velocity, mean activation."""

        def initialize_episode(self, physics: Any) -> None:
            """Runs the suite's reset (it measures the stand height), then undoes its randomness."""
            super().initialize_episode(physics)
            half = _DOG_AZIMUTH / 2
            physics.named.data.qpos["root"][3:] = (math.cos(half), 0.0, 0.0, math.sin(half))
            physics.data.qvel[:] = 0.0
            physics.data.act[:] = physics.model.actuator_ctrlrange.mean(axis=1)

    return FixedStartDog


def _build_tadpole_dm(
    spec: TaskSpec, seed: int, cache_dir: Path | None, sky: bytes | None = None
) -> Any:
    """Returns the modified dm_control ``control.Environment`` for a paper Humanoid/Dog task."""
    from dm_control.rl import control
    from dm_control.suite import dog, humanoid

    random = np.random.RandomState(seed)
    if spec.domain == "humanoid":
        xml, assets = humanoid.get_model_and_assets()
        physics = humanoid.Physics.from_xml_string(
            _humanoid_xml(xml, sky), _texture_assets(assets, cache_dir, sky)
        )
        speed = {"stand": 0.0, "walk": humanoid._WALK_SPEED, "run": humanoid._RUN_SPEED}
        task = _fixed_pose_humanoid_cls()(
            move_speed=speed[spec.task], pure_state=False, random=random
        )
        control_timestep = humanoid._CONTROL_TIMESTEP
    elif spec.domain == "dog":
        xml, assets = dog.get_model_and_assets(floor_size=_FLOOR_HALF_SIZE, remove_ball=True)
        physics = dog.Physics.from_xml_string(
            _dog_xml(xml, sky), _texture_assets(assets, cache_dir, sky)
        )
        if spec.task == "stand":
            task = _fixed_start_dog_cls(dog.Stand)(random=random)
        else:
            speed = {"walk": dog._WALK_SPEED, "trot": dog._TROT_SPEED, "run": dog._RUN_SPEED}
            task = _fixed_start_dog_cls(dog.Move)(move_speed=speed[spec.task], random=random)
        control_timestep = dog._CONTROL_TIMESTEP
    else:
        raise ValueError(f"no TADPoLe variant of domain {spec.domain!r}")
    assert spec.episode_steps is not None
    return control.Environment(
        physics,
        task,
        time_limit=spec.episode_steps * control_timestep,
        control_timestep=control_timestep,
    )


def _build_suite_dm(spec: TaskSpec, seed: int) -> Any:
    """Returns the unmodified dm_control suite environment."""
    from dm_control import suite

    return suite.load(spec.domain, spec.task, task_kwargs={"random": seed})


class DmControlSim:
    """A dm_control ``control.Environment`` behind the ``Sim`` interface."""

    def __init__(self, env: Any) -> None:
        """Wraps ``env``; actions in [-1, 1] are rescaled to its action spec."""
        self.env = env
        spec = env.action_spec()
        self._low = np.broadcast_to(spec.minimum, spec.shape).astype(np.float64)
        self._high = np.broadcast_to(spec.maximum, spec.shape).astype(np.float64)
        self.action_dim = int(spec.shape[0])
        self.obs_dim = int(
            sum(np.prod(v.shape, dtype=int) for v in env.observation_spec().values())
        )
        # dm_control keeps the limit private; it is time_limit / control_timestep, a whole number.
        self.episode_steps = int(round(env._step_limit))
        self.dt = float(env.control_timestep())
        self.model = env.physics.model.ptr
        self.data = env.physics.data.ptr

    @staticmethod
    def _flatten(observation: Mapping[str, Any]) -> np.ndarray:
        """Concatenates the observation dict, in its order, into one vector."""
        return np.concatenate(
            [np.asarray(v, dtype=np.float64).ravel() for v in observation.values()]
        )

    def reset(self, seed: int | None) -> np.ndarray:
        """Starts an episode; ``seed`` re-seeds the task's random state first."""
        if seed is not None:
            self.env.task.random.seed(seed)
        return self._flatten(self.env.reset().observation)

    def step(self, action: np.ndarray) -> SimStep:
        """Steps one control step with ``action`` mapped from [-1, 1] to the action spec."""
        native = self._low + (action + 1.0) * 0.5 * (self._high - self._low)
        ts = self.env.step(native)
        last = bool(ts.last())
        return SimStep(
            obs=self._flatten(ts.observation),
            reward=float(ts.reward or 0.0),
            ended=last,
            terminal=last and ts.discount == 0.0,
            success=None,
        )

    def close(self) -> None:
        """Frees the physics."""
        self.env.close()
