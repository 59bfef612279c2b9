"""TADPoLe environments: dm_control Humanoid/Dog variants, Meta-World tasks and plain suite tasks.

``make_env(name)`` returns a ``gymnasium.Env`` whose observation is the flat proprioceptive state
(float32), whose actions live in [-1, 1], and whose ``render()`` is the uint8 (H, W, 3) frame the
TADPoLe reward is computed from. ``info["gt_reward"]`` always carries the task's own reward (summed
over the action repeat) and Meta-World adds ``info["success"]``; the actor swaps the returned
reward for the text reward plus ``success_bonus * success`` (see ``step_reward``).

The Humanoid and Dog variants follow the paper (Section 4.1) and the authors' env patches: grass
floor and blue skybox (``textures.py``), 300 simulator control steps per episode, a fixed initial
pose, and a front camera that tracks the body as camera 0. Their reward functions are unchanged.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NamedTuple, Protocol

import gymnasium as gym
import numpy as np

from tadpole.actor import rendering, textures

rendering.ensure_gl_backend()  # MUJOCO_GL is read when mujoco is first imported

import mujoco  # noqa: E402

RenderQuality = Literal["paper", "fast"]
CameraRef = int | str
Family = Literal["tadpole", "suite", "metaworld"]

# Noise levels: the paper's image goal-task range, which it reuses for Meta-World (the authors'
# example commands pass 500 instead).
_IMAGE_NOISE_RANGE = (400, 500)


@dataclass(frozen=True)
class TaskSpec:
    """Everything that defines one task variant; ``make_env`` arguments override some fields."""

    name: str  # public name, e.g. "humanoid-walk" or "mw-door-open"
    family: Family  # "tadpole": modified dm_control; "suite": plain dm_control; "metaworld"
    domain: str  # dm_control domain ("humanoid", "dog", ...) or "metaworld"
    task: str  # dm_control task ("walk") or Meta-World v3 env name ("door-open-v3")
    prompt: str  # default text prompt for the diffusion reward
    render_size: tuple[int, int]  # (height, width) of reward frames
    camera: CameraRef  # reward camera: name or id (camera 0 for dm_control)
    action_repeat: int  # simulator control steps per agent step
    episode_steps: int | None  # simulator control steps per episode; None: the suite's own limit
    success_bonus: float  # weight of the sparse success signal added to the text reward
    flipped_cameras: tuple[str, ...] = ()  # cameras whose frames come out upside-down: flipped
    # Cameras moved to a new position (orientation kept) before rendering, by name.
    moved_cameras: tuple[tuple[str, tuple[float, float, float]], ...] = ()
    # Noise-level range [low, high) of the diffusion timestep t the task's frames are scored at.
    noise_range: tuple[int, int] = _IMAGE_NOISE_RANGE


# --- task registry --------------------------------------------------------------------------

_HUMANOID_SIZE = (480, 480)
_DOG_SIZE = (512, 512)
_METAWORLD_SIZE = (448, 448)
_SUITE_SIZE = (64, 64)

_TADPOLE_EPISODE_STEPS = 300  # humanoid 7.5 s at 0.025 s, dog 4.5 s at 0.015 s
_METAWORLD_AGENT_STEPS = 200
_DEFAULT_ACTION_REPEAT = 2
_METAWORLD_SUCCESS_BONUS = 2.0

# Meta-World's corner cameras are rolled upside down (they were made for mujoco-py's bottom-up
# pixel readout); the authors' frames are these renders flipped vertically.
_METAWORLD_FLIPPED = ("corner", "corner2", "corner3", "corner4")
# The authors move corner2 (default pos (1.3, -0.2, 1.1)) closer, keeping its orientation; in
# Meta-World v3 that is exactly corner4's pose. The default pose's view is much wider.
_METAWORLD_MOVED = (("corner2", (0.75, 0.075, 0.7)),)

# A Meta-World task's noise-level range can be set on its own here (default: the paper's).
_METAWORLD_NOISE_RANGES: Mapping[str, tuple[int, int]] = {}  # task -> range; default: the paper

_TADPOLE_PROMPTS = {
    ("humanoid", "stand"): "a person standing",
    ("humanoid", "walk"): "a person walking",
    ("humanoid", "run"): "a person running",
    ("dog", "stand"): "a dog standing",
    ("dog", "walk"): "a dog walking",
    ("dog", "trot"): "a dog trotting",
    ("dog", "run"): "a dog running",
}

_METAWORLD_PROMPTS = {
    "door-open": "opening a door",
    "door-close": "closing a door",
    "drawer-open": "opening a drawer",
    "drawer-close": "closing a drawer",
    "window-open": "opening a window",
    "window-close": "closing a window",
    "coffee-push": "pushing a white mug towards the coffee machine",
    "button-press": "pressing a button",
    "soccer": "pushing a soccer ball into the net",
    "peg-insert-side": "inserting a peg into the slot",
    "shelf-place": "placing an object on the shelf",
    "lever-pull": "pulling a lever",
}

# Suite domains whose actions or episodes are unbounded (no [-1, 1] rescaling, no time limit).
_UNSUPPORTED_SUITE_DOMAINS = frozenset({"lqr"})

_GERUNDS = {
    "walk": "walking",
    "run": "running",
    "stand": "standing",
    "trot": "trotting",
    "hop": "hopping",
    "swim": "swimming",
    "fetch": "fetching a ball",
    "swingup": "swinging up",
    "swingup_sparse": "swinging up",
    "balance": "balancing",
    "balance_sparse": "balancing",
    "spin": "spinning",
    "catch": "catching a ball",
    "escape": "escaping",
}


def _tadpole_spec(domain: str, task: str) -> TaskSpec:
    """Returns the spec of a paper Humanoid/Dog variant."""
    return TaskSpec(
        name=f"{domain}-{task}",
        family="tadpole",
        domain=domain,
        task=task,
        prompt=_TADPOLE_PROMPTS[(domain, task)],
        render_size=_HUMANOID_SIZE if domain == "humanoid" else _DOG_SIZE,
        camera=0,
        action_repeat=_DEFAULT_ACTION_REPEAT,
        episode_steps=_TADPOLE_EPISODE_STEPS,
        success_bonus=0.0,
    )


def _metaworld_spec(task: str) -> TaskSpec:
    """Returns the spec of a paper Meta-World task."""
    return TaskSpec(
        name=f"mw-{task}",
        family="metaworld",
        domain="metaworld",
        task=f"{task}-v3",
        prompt=_METAWORLD_PROMPTS[task],
        render_size=_METAWORLD_SIZE,
        camera="corner2",
        action_repeat=_DEFAULT_ACTION_REPEAT,
        episode_steps=_METAWORLD_AGENT_STEPS * _DEFAULT_ACTION_REPEAT,
        success_bonus=_METAWORLD_SUCCESS_BONUS,
        flipped_cameras=_METAWORLD_FLIPPED,
        moved_cameras=_METAWORLD_MOVED,
        noise_range=_METAWORLD_NOISE_RANGES.get(task, _IMAGE_NOISE_RANGE),
    )


#: The paper's tasks, by public name.
TASKS: Mapping[str, TaskSpec] = OrderedDict(
    [(s.name, s) for s in (_tadpole_spec(d, t) for d, t in _TADPOLE_PROMPTS)]
    + [(s.name, s) for s in (_metaworld_spec(t) for t in _METAWORLD_PROMPTS)]
)


def _suite_prompt(domain: str, task: str) -> str:
    """Returns a generic prompt for a plain suite task, e.g. "a cheetah running"."""
    noun = domain.replace("_", " ")
    gerund = _GERUNDS.get(task)
    return f"a {noun} {gerund}" if gerund else f"a {noun} doing the {task.replace('_', ' ')} task"


def _suite_tasks() -> list[tuple[str, str]]:
    """Returns the supported plain dm_control suite (domain, task) pairs."""
    from dm_control import suite

    return [(d, t) for d, t in suite.ALL_TASKS if d not in _UNSUPPORTED_SUITE_DOMAINS]


def list_tasks() -> list[str]:
    """Returns every valid task name: the paper's tasks first, then plain suite tasks."""
    suite_names = [f"{d}-{t}" for d, t in _suite_tasks()]
    return list(TASKS) + sorted(n for n in suite_names if n not in TASKS)


def task_spec(name: str) -> TaskSpec:
    """Returns the spec for a task name; ValueError (listing the valid names) if it is unknown."""
    if name in TASKS:
        return TASKS[name]
    domain, _, task = name.partition("-")
    if (domain, task) in _suite_tasks():
        return TaskSpec(
            name=name,
            family="suite",
            domain=domain,
            task=task,
            prompt=_suite_prompt(domain, task),
            render_size=_SUITE_SIZE,
            camera=0,
            action_repeat=_DEFAULT_ACTION_REPEAT,
            episode_steps=None,
            success_bonus=0.0,
        )
    raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(list_tasks())}")


def check_noise_range(noise_range: Sequence[int]) -> tuple[int, int]:
    """Returns ``noise_range`` as (low, high); ValueError unless 0 <= low < high, both integers."""
    values = tuple(noise_range)
    if len(values) != 2 or not all(
        isinstance(v, int | np.integer) and not isinstance(v, bool) for v in values
    ):
        raise ValueError(f"noise_range must be two integers (low, high), got {noise_range!r}")
    low, high = int(values[0]), int(values[1])
    if not 0 <= low < high:
        raise ValueError(f"noise_range [{low}, {high}) must satisfy 0 <= low < high")
    return low, high


def step_reward(text_reward: float, success: bool | float, bonus: float) -> float:
    """Returns the actor's reward: the dense text reward plus ``bonus`` when the task succeeded."""
    return float(text_reward) + float(bonus) * float(success)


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


# --- simulators behind one small interface -------------------------------------------------


class SimStep(NamedTuple):
    """What one simulator control step gives back."""

    obs: np.ndarray  # flat state, float64
    reward: float  # the task's own reward for this step
    ended: bool  # the simulator ended the episode (time limit or termination)
    terminal: bool  # ended by reaching a terminal state (not by a time limit)
    success: float | None  # Meta-World's success flag; None where the task has none


class Sim(Protocol):
    """A simulator the TADPoLe env drives: one control step at a time, actions in [-1, 1]."""

    model: mujoco.MjModel  # for rendering
    data: mujoco.MjData  # for rendering
    action_dim: int  # size of the action vector
    obs_dim: int  # size of the flat state vector
    episode_steps: int  # control steps before the simulator's own time limit
    dt: float  # seconds of simulated time per control step

    def reset(self, seed: int | None) -> np.ndarray:
        """Starts an episode (re-seeding first if ``seed`` is given) and returns the state."""
        ...

    def step(self, action: np.ndarray) -> SimStep:
        """Applies an action in [-1, 1] for one control step."""
        ...

    def close(self) -> None:
        """Frees the simulator."""
        ...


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


class MetaWorldSim:
    """A single-task Meta-World v3 env behind the ``Sim`` interface; a new placement per reset.

    As in the authors' wrapper, the random vector is unfrozen: every reset draws a new object and
    goal placement, from the env's own generator, so the placements follow from the seed.
    """

    def __init__(self, env_name: str, seed: int, episode_steps: int) -> None:
        """Builds ``env_name`` (e.g. "door-open-v3"); ``seed`` seeds its sequence of placements."""
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        env = ALL_V3_ENVIRONMENTS[env_name]()
        # Goal hidden from the state, as in the authors' runs (the text reward must find it).
        env._partially_observable = True
        env.__dict__.pop("sawyer_observation_space", None)  # cached; depends on observability
        env._set_task_called = True
        env.seeded_rand_vec = True  # draw placements from env.np_random, not numpy's global RNG
        env._freeze_rand_vec = False  # a new placement at every reset (the authors' wrapper)
        env.seed(seed)
        if episode_steps > env.max_path_length:
            env.max_path_length = episode_steps
        self.env = env
        action_shape = env.action_space.shape
        assert action_shape is not None
        self.action_dim = int(action_shape[0])
        self.obs_dim = int(env.sawyer_observation_space.shape[0])
        self.episode_steps = episode_steps
        self.dt = float(env.dt)
        self.model = env.model
        self.data = env.data

    def reset(self, seed: int | None) -> np.ndarray:
        """Starts an episode at the next placement; a ``seed`` restarts the placement sequence."""
        if seed is not None:
            self.env.seed(seed)
        obs, _ = self.env.reset()
        return np.asarray(obs, dtype=np.float64)

    def step(self, action: np.ndarray) -> SimStep:
        """Steps one env step (Meta-World's frame skip included)."""
        obs, reward, terminated, truncated, info = self.env.step(action.astype(np.float32))
        return SimStep(
            obs=np.asarray(obs, dtype=np.float64),
            reward=float(reward),
            ended=bool(terminated or truncated),
            terminal=bool(terminated),
            success=float(info["success"]),
        )

    def close(self) -> None:
        """Frees the env (and any renderer Meta-World made)."""
        self.env.close()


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
