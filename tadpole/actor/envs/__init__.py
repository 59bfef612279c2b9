"""TADPoLe environments: dm_control Humanoid/Dog variants, Meta-World tasks and plain suite tasks.

``make_env(name)`` returns a ``gymnasium.Env`` whose observation is the flat proprioceptive state
(float32), whose actions live in [-1, 1], and whose ``render()`` is the uint8 (H, W, 3) frame the
TADPoLe reward is computed from. ``info["gt_reward"]`` always carries the task's own reward (summed
over the action repeat) and Meta-World adds ``info["success"]``; the actor swaps the returned
reward for the text reward plus ``success_bonus * success`` (see ``step_reward``).

The Humanoid and Dog variants follow the paper (Section 4.1) and the authors' env patches: grass
floor and blue skybox (``textures.py``), 300 simulator control steps per episode, a fixed initial
pose, and a front camera that tracks the body as camera 0. Their reward functions are unchanged.

The package's modules, one job each: `tasks` (the registry), `sim` (the simulator interface),
`dmc` (dm_control scenes and `DmControlSim`), `meta_world` (`MetaWorldSim`), `frames` (rendering)
and `env` (`TadpoleEnv` and `make_env`). The names users import are re-exported here.
"""

from __future__ import annotations

from tadpole.actor.envs.dmc import DmControlSim
from tadpole.actor.envs.env import TadpoleEnv, make_env
from tadpole.actor.envs.frames import FrameRenderer
from tadpole.actor.envs.meta_world import MetaWorldSim
from tadpole.actor.envs.sim import Sim, SimStep
from tadpole.actor.envs.tasks import (
    _METAWORLD_NOISE_RANGES,
    TASKS,
    CameraRef,
    Family,
    RenderQuality,
    TaskSpec,
    check_noise_range,
    list_tasks,
    step_reward,
    task_spec,
)

__all__ = [
    "TASKS",
    "_METAWORLD_NOISE_RANGES",
    "CameraRef",
    "DmControlSim",
    "Family",
    "FrameRenderer",
    "MetaWorldSim",
    "RenderQuality",
    "Sim",
    "SimStep",
    "TadpoleEnv",
    "TaskSpec",
    "check_noise_range",
    "list_tasks",
    "make_env",
    "step_reward",
    "task_spec",
]
