"""Registered Gymnasium ids for the TADPoLe tasks, rewarded by a reward server.

    import gymnasium as gym
    import tadpole.integrations.envs  # registers the ids

    env = gym.make("tadpole/HumanoidStand-v0", prompt="a person standing",
                   reward_server="127.0.0.1:50051")

or, without the import, `gym.make("tadpole.integrations.envs:tadpole/HumanoidStand-v0", ...)`
(Gymnasium imports the module named before the colon). Any library that takes an env id can
use them. Each id is `tadpole.actor.envs.make_env(task)` (the paper's scenes, cameras, render
sizes and episode lengths; the `sim` extra) under `tadpole.gym.TadpoleReward`: the reward is
the text reward of each rendered frame, scored at the task's noise-level range, plus the
task's success bonus (Meta-World: 2 * success), as `tadpole actor` rewards it; the task's own
reward stays in `info["gt_reward"]`.

The ids: `tadpole/HumanoidStand-v0` ... for `humanoid-{stand,walk,run}`,
`dog-{stand,walk,trot,run}`, `cartpole-{swingup,balance}` and the 12 Meta-World tasks as
`tadpole/MetaWorldDoorOpen-v0` ...
(`TASK_IDS` maps each id to its task). `gym.make` keywords: `prompt` (default: the task's
prompt), `reward_server` (HOST:PORT) or `client` (any `score()`-er, e.g. a `RewardClient`),
`token` (default: `TADPOLE_TOKEN`), `mode`, `weight`, `seed`, `noise_level`, `score_options`
(as `TadpoleReward` takes them) and `make_env`'s `render_size`, `render_quality`, `camera`,
`action_repeat`, `noise_range`.
"""

from __future__ import annotations

import os
from typing import Any

from tadpole.common.extras import require
from tadpole.common.tasks import TASK_SIZES

try:
    import gymnasium as gym
except ModuleNotFoundError as e:
    raise require(e, "tadpole.integrations.envs", "sim") from None

__all__ = ["TASK_IDS", "make", "register_all", "task_id"]

NAMESPACE = "tadpole"
_TASKS = [
    *(f"humanoid-{t}" for t in ("stand", "walk", "run")),
    *(f"dog-{t}" for t in ("stand", "walk", "trot", "run")),
    *(t for t in TASK_SIZES if t.startswith("mw-")),  # the paper's 12 Meta-World tasks
    "cartpole-swingup",
    "cartpole-balance",
]
_ENV_OPTIONS = ("render_size", "render_quality", "camera", "action_repeat", "noise_range", "sky")


def task_id(task: str) -> str:
    """The id of a task: `humanoid-stand` -> `tadpole/HumanoidStand-v0`
    (`mw-door-open` -> `tadpole/MetaWorldDoorOpen-v0`)."""
    parts = task.split("-")
    if parts[0] == "mw":
        parts[0] = "meta_world"
    name = "".join(word.capitalize() for p in parts for word in p.split("_"))
    return f"{NAMESPACE}/{name}-v0"


TASK_IDS: dict[str, str] = {task_id(t): t for t in _TASKS}
"""Each registered id and the TADPoLe task it makes."""


class _TaskReward(gym.Wrapper):
    """The task's success bonus on top of the text reward, as the actors add it (`bonus` 0:
    none); its `spec` is the registered one as made, not a deep copy (a client in the
    `gym.make` keywords, holding locks and channels, cannot be copied)."""

    def __init__(self, env: gym.Env, bonus: float):
        super().__init__(env)
        self.bonus = bonus

    @property  # gymnasium's Wrapper.spec is a writeable attribute there
    def spec(self) -> Any:  # type: ignore[override]
        return self.env.unwrapped.spec

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        from tadpole.actor.envs import step_reward

        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.bonus:
            reward = step_reward(float(reward), info.get("success", 0.0), self.bonus)
        return obs, reward, terminated, truncated, info


def make(
    task: str,
    *,
    prompt: str | None = None,
    reward_server: str | None = None,
    client: Any = None,
    token: str | None = None,
    seed: int = 0,
    render_mode: str | None = "rgb_array",
    **options: Any,
) -> gym.Env:
    """The TADPoLe task `task` rewarded by `client` (or a `RewardClient` for `reward_server`)."""
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"the TADPoLe tasks render rgb_array frames, not {render_mode!r}")
    if (client is None) == (reward_server is None):
        raise ValueError(
            "pass reward_server='HOST:PORT' (a running `tadpole serve`) or client=, not both"
        )
    env_options = {k: options.pop(k) for k in _ENV_OPTIONS if k in options}
    try:
        from tadpole.actor.envs import make_env
    except ModuleNotFoundError as e:
        raise require(e, f"gym.make({task_id(task)!r})", "sim") from None
    from tadpole.gym import TadpoleReward

    env = make_env(task, seed=seed, **env_options)
    if client is None:
        from tadpole.client import RewardClient

        if reward_server is None:
            raise ValueError(f"{task}: give reward_server='HOST:PORT' (or a client) to score")

        client = RewardClient(reward_server, token=token or os.environ.get("TADPOLE_TOKEN"))
    score_options = {"noise_range": env.noise_range, **(options.pop("score_options", None) or {})}
    prompt = env.task_spec.prompt if prompt is None else prompt
    wrapped = TadpoleReward(env, prompt, client, seed=seed, score_options=score_options, **options)
    bonus = float(env.task_spec.success_bonus) if options.get("mode", "replace") == "replace" else 0
    return _TaskReward(wrapped, bonus)


def register_all() -> None:
    """Register every id in `TASK_IDS` (idempotent)."""
    for env_id, task in TASK_IDS.items():
        if env_id not in gym.registry:
            gym.register(
                env_id,
                entry_point=make,  # type: ignore[arg-type]  # gymnasium's EnvCreator protocol
                kwargs={"task": task},
                disable_env_checker=True,
            )


register_all()
