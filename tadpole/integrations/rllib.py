"""RLlib: TADPoLe text rewards inside RLlib's EnvRunners, through the Gymnasium wrappers.

    from ray.rllib.algorithms.ppo import PPOConfig
    from tadpole.integrations.rllib import register

    register()  # the env name "tadpole"
    config = (
        PPOConfig()
        .environment("tadpole", env_config={
            "env": "InvertedPendulum-v5", "env_kwargs": {"width": 64, "height": 64},
            "prompt": "a pole balanced upright", "reward_server": "10.0.0.5:50051",
        })
        .env_runners(num_envs_per_env_runner=4, gym_env_vectorize_mode="vector_entry_point")
    )

Every EnvRunner builds its envs with `env_creator(env_config)` in its own process, and its own
`RewardClient` there (gRPC channels are not sent between processes). With
`gym_env_vectorize_mode="vector_entry_point"` an EnvRunner's sub-envs are one
`SyncVectorEnv` under `tadpole.gym.TadpoleVectorReward`: ONE Score request per step for all of
them. With RLlib's default ("sync") each sub-env is wrapped in `tadpole.gym.TadpoleReward`
(one request per sub-env and step).

`env_config` keys: `env` (a Gymnasium id, made with `render_mode="rgb_array"` and
`env_kwargs`), `prompt`, `reward_server` (HOST:PORT, or a comma list), `token` (default: the
`TADPOLE_TOKEN` environment variable of the EnvRunner's process), and the wrappers' options
`mode`, `weight`, `size`, `seed`, `noise_level`, `score_options`. Each EnvRunner (and each
sub-env with the "sync" mode) scores with its own seed stream, derived from `seed`, the
EnvRunner's `worker_index` and the sub-env's `vector_index` (in "vector_entry_point" mode RLlib
does not pass the worker index: remote EnvRunners are told apart by their Ray actor ids, so
their streams differ from run to run).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

from tadpole.common.extras import require
from tadpole.common.seeds import derive

try:
    import gymnasium as gym
    from ray.tune.registry import register_env
except ModuleNotFoundError as e:
    raise require(e, "tadpole.integrations.rllib", "rllib") from None

__all__ = ["ENV_NAME", "env_creator", "register"]

ENV_NAME = "tadpole"
"""The name `register()` gives the env: `config.environment("tadpole", env_config=...)`."""

_WRAPPER_OPTIONS = ("mode", "weight", "size", "noise_level", "score_options")
_KEYS = {"env", "env_kwargs", "prompt", "reward_server", "token", "seed", "num_envs"}
_KEYS |= set(_WRAPPER_OPTIONS)


def _client(config: Mapping[str, Any]) -> Any:
    from tadpole.client import RewardClient

    address = config.get("reward_server")
    if not address:
        raise ValueError("env_config needs 'reward_server': the reward server's HOST:PORT")
    return RewardClient(address, token=config.get("token") or os.environ.get("TADPOLE_TOKEN"))


def _worker(env_config: Mapping[str, Any]) -> int | str:
    """The EnvRunner's `worker_index`; RLlib's vector entry point passes a plain dict without
    it, so there the EnvRunner's Ray actor id tells the runners' seed streams apart."""
    index = getattr(env_config, "worker_index", None)
    if index is not None:
        return int(index)
    import ray

    actor = ray.get_runtime_context().get_actor_id() if ray.is_initialized() else None
    return actor or 0


def env_creator(env_config: Mapping[str, Any]) -> Any:
    """The env of one EnvRunner: `TadpoleReward(env)`, or with `num_envs` (RLlib's
    "vector_entry_point" mode) `TadpoleVectorReward(SyncVectorEnv([env] * num_envs))`."""
    config = dict(env_config)
    unknown = sorted(set(config) - _KEYS)
    if unknown:
        raise ValueError(f"unknown env_config keys {unknown}; known: {sorted(_KEYS)}")
    for key in ("env", "prompt"):
        if not config.get(key):
            raise ValueError(f"env_config needs {key!r}")
    from tadpole.gym import TadpoleReward, TadpoleVectorReward

    worker = _worker(env_config)
    kwargs = dict(config.get("env_kwargs") or {})
    options = {k: config[k] for k in _WRAPPER_OPTIONS if k in config}
    client = _client(config)

    def make() -> gym.Env:
        return gym.make(config["env"], render_mode="rgb_array", **kwargs)

    base_seed = int(config.get("seed", 0))
    if "num_envs" in config:  # one request per step for all of this EnvRunner's sub-envs
        vector = gym.vector.SyncVectorEnv([make] * int(config["num_envs"]))
        seed = derive("rllib", base_seed, worker)
        return TadpoleVectorReward(vector, config["prompt"], client, seed=seed, **options)
    vector_index = int(getattr(env_config, "vector_index", 0))
    seed = derive("rllib", base_seed, worker, vector_index)
    return TadpoleReward(make(), config["prompt"], client, seed=seed, **options)


def register(name: str = ENV_NAME) -> str:
    """Register `env_creator` with RLlib (Tune's env registry) as `name`; returns `name`."""
    register_env(name, env_creator)
    return name
