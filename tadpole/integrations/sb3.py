"""Stable-Baselines3: TADPoLe text rewards for a VecEnv, one Score request per step for all envs.

    from stable_baselines3 import PPO
    from tadpole.client import RewardClient
    from tadpole.integrations.sb3 import make_vec_env

    client = RewardClient("127.0.0.1:50051")
    venv = make_vec_env("InvertedPendulum-v5", 4, "a pole balanced upright", client,
                        env_kwargs={"width": 64, "height": 64})
    PPO("MlpPolicy", venv).learn(10_000)

SB3's VecEnvs reset a finished sub-env inside `step_wait`, before a wrapper above them could
render it, so each sub-env is wrapped in `FrameInInfo`: it renders after every step and puts
the frame in `info["tadpole_frame"]`, the frame that ended the episode included. `TadpoleVecReward`
takes the N frames out of the infos, scores them in ONE request and returns `weight *` the text
rewards (`mode="replace"`) or the env's rewards plus them (`mode="add"`). Each env's info gets
`gt_reward`, `text_reward`, `align`, `rec`, `reward_seed` (and `timestep_seed`,
`rec_negative`), as `tadpole.gym.TadpoleVectorReward` gives them; seeds follow the same rule
(`tadpole.common.seeds`: sub-env i is source i), and so does the noise level (one t per
episode by default, `noise_level="frame"` per frame).

Works with `DummyVecEnv` and `SubprocVecEnv` (the frames come back with the infos). Wrap it in
`VecMonitor` to log the text returns.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from tadpole.common.extras import require
from tadpole.common.scoring import FrameScorer
from tadpole.common.seeds import frame_seed, timestep_seed

try:
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecEnvWrapper
except ModuleNotFoundError as e:
    raise require(e, "tadpole.integrations.sb3", "sb3") from None

from tadpole.gym import Mode, NoiseLevel, Size, _require_rgb_array, _Settings, prepare_frame

__all__ = ["FrameInInfo", "TadpoleVecReward", "make_vec_env"]

FRAME_KEY = "tadpole_frame"


class FrameInInfo(gym.Wrapper):
    """Renders after every step and puts the (H, W, 3) frame in `info["tadpole_frame"]`."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        _require_rgb_array(env.render_mode)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, FRAME_KEY: self.env.render()}


class TadpoleVecReward(VecEnvWrapper):
    """A VecEnv whose rewards are the text rewards of its sub-envs' frames (see the module).

    The sub-envs must be wrapped in `FrameInInfo` (`make_vec_env` does). `size` resizes
    frames; `score_options` go to every `score` call (`noise_range`, `variant`, ...).
    """

    def __init__(
        self,
        venv: VecEnv,
        prompt: str,
        client: FrameScorer,
        *,
        mode: Mode = "replace",
        weight: float = 1.0,
        size: Size | None = None,
        seed: int = 0,
        score_options: Mapping[str, Any] | None = None,
        noise_level: NoiseLevel = "episode",
    ):
        super().__init__(venv)
        self.settings = _Settings(
            prompt, client, mode, weight, size, seed, score_options, noise_level
        )
        self.episodes = np.full(self.num_envs, -1, np.int64)
        self.episode_steps = np.zeros(self.num_envs, np.int64)

    def reset(self) -> Any:
        """Reset every sub-env; each starts its next episode."""
        obs = self.venv.reset()
        self.episodes += 1
        self.episode_steps[:] = 0
        return obs

    def step_wait(self) -> tuple[Any, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """The sub-envs' step; their N frames scored in one request."""
        if (self.episodes < 0).any():
            raise RuntimeError("call reset() before step()")
        obs, gt_rewards, dones, infos = self.venv.step_wait()
        if any(FRAME_KEY not in info for info in infos):
            raise ValueError(
                "the sub-envs put no frame in their infos: wrap each in "
                "tadpole.integrations.sb3.FrameInInfo (make_vec_env does)"
            )
        frames = [prepare_frame(info.pop(FRAME_KEY), self.settings.size) for info in infos]
        if len({f.shape for f in frames}) > 1:
            raise ValueError(f"sub-env frames differ in size {sorted({f.shape for f in frames})}")
        s = self.settings.seed
        steps = [(i, int(self.episodes[i]), int(self.episode_steps[i])) for i in range(len(infos))]
        seeds = [frame_seed(s, i, e, t) for i, e, t in steps]
        t_seeds = [timestep_seed(s, i, e) for i, e, _ in steps]
        result = self.settings.score(np.stack(frames), seeds, t_seeds)
        gt = np.asarray(gt_rewards, dtype=np.float64)
        rewards = np.asarray(self.settings.reward(gt, result.rewards), dtype=np.float32)
        for i, info in enumerate(infos):
            info.update(
                gt_reward=float(gt[i]),
                text_reward=float(result.rewards[i]),
                align=float(result.align[i]),
                rec=float(result.rec[i]),
                reward_seed=seeds[i],
            )
            if self.settings.noise_level == "episode":
                info["timestep_seed"] = t_seeds[i]
            if result.rec_negative.size:  # the contrastive variant
                info["rec_negative"] = float(result.rec_negative[i])
        self.episode_steps += 1
        done = np.asarray(dones, bool)  # SB3 has reset these: their next step starts an episode
        self.episodes[done] += 1
        self.episode_steps[done] = 0
        return obs, rewards, dones, infos


def make_vec_env(
    env: str | Callable[[], gym.Env],
    n_envs: int,
    prompt: str,
    client: FrameScorer,
    *,
    env_kwargs: Mapping[str, Any] | None = None,
    subprocess: bool = False,
    seed: int | None = None,
    reward_seed: int = 0,
    **reward_options: Any,
) -> TadpoleVecReward:
    """`n_envs` copies of `env` (a Gymnasium id made with `render_mode="rgb_array"` and
    `env_kwargs`, or a function returning an env), each in `FrameInInfo`, in a `DummyVecEnv`
    (`subprocess=True`: `SubprocVecEnv`), under `TadpoleVecReward(prompt, client,
    seed=reward_seed, **reward_options)`. `seed` seeds the sub-envs' resets (seed + i), as
    SB3's own `make_vec_env` does; `reward_seed` the frames' scoring seeds."""
    if isinstance(n_envs, bool) or not isinstance(n_envs, int) or n_envs < 1:
        raise ValueError(f"n_envs must be a positive int, got {n_envs!r}")
    kwargs = dict(env_kwargs or {})

    def one() -> gym.Env:
        made = gym.make(env, render_mode="rgb_array", **kwargs) if isinstance(env, str) else env()
        return FrameInInfo(made)

    fns: Sequence[Callable[[], gym.Env]] = [one] * n_envs
    venv: VecEnv = SubprocVecEnv(list(fns)) if subprocess else DummyVecEnv(list(fns))
    if seed is not None:
        venv.seed(seed)
    return TadpoleVecReward(venv, prompt, client, seed=reward_seed, **reward_options)
