"""Meta-World v3 simulators behind the `Sim` interface: a new object and goal placement per
reset.
"""

from __future__ import annotations

import numpy as np

from tadpole.actor import rendering
from tadpole.actor.envs.sim import SimStep

rendering.ensure_gl_backend()  # MUJOCO_GL is read when mujoco is first imported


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
