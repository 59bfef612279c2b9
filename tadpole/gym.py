"""Gymnasium wrappers that give any env the TADPoLe text reward from a reward server.

    env = TadpoleReward(gym.make("InvertedPendulum-v5", render_mode="rgb_array"),
                        "a pole balanced upright", RewardClient("127.0.0.1:50051"))

After each step the wrapper renders the env (`render_mode="rgb_array"`), scores the frame
against the prompt and returns `weight * text_reward` in place of the env's reward
(`mode="replace"`) or added to it (`mode="add"`). The env's own reward stays in
`info["gt_reward"]`; the server's terms are `info["text_reward"]`, `info["align"]` and
`info["rec"]` (and `info["rec_negative"]` for the contrastive variant), and
`info["reward_seed"]` is the seed the frame was scored with.

Seeds are deterministic: frame `step` of episode `episode` of sub-env `index` is scored with
`tadpole.common.seeds.frame_seed(seed, index, episode, step)`, so the same trajectory gets the
same rewards from the same server and model, whatever else shares its batches. Episodes count
resets from 0.

The noise level t is drawn once per episode by default (`noise_level="episode"`, the
authors' draw; the source noise stays fresh per frame): every frame of an episode is sent
with one timestep seed, `timestep_seed(seed, index, episode)`, in `info["timestep_seed"]`.
`noise_level="frame"` draws t per frame from the frame's seed.

`TadpoleVectorReward` does the same for a `gymnasium.vector.VectorEnv` whose `render()` gives
the N sub-env frames (e.g. `SyncVectorEnv` of rgb_array envs): one request per step for all N,
each sub-env's episodes with their own noise level.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Literal, SupportsFloat

import numpy as np
from PIL import Image

from tadpole.common.extras import require
from tadpole.common.scoring import FrameScorer, RewardResult
from tadpole.common.seeds import frame_seed, timestep_seed, video_seed

try:
    import gymnasium as gym
    from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
except ModuleNotFoundError as e:  # one line: which extra installs it
    raise require(e, "tadpole.gym", "gym") from None

Mode = Literal["replace", "add"]
NoiseLevel = Literal["episode", "frame"]
Alignment = Literal["reset", "step"]
Camera = int | str
Size = int | tuple[int, int]


def frame_size(size: Size | None) -> tuple[int, int] | None:
    """`size` (an int or (height, width)) as (height, width); ValueError if not positive."""
    if size is None:
        return None
    hw = (size, size) if isinstance(size, int) else tuple(size)
    if len(hw) != 2 or not all(isinstance(s, int) and not isinstance(s, bool) for s in hw):
        raise ValueError(f"size must be an int or (height, width), got {size!r}")
    if min(hw) <= 0:
        raise ValueError(f"size must be positive, got {size!r}")
    return hw[0], hw[1]


def prepare_frame(frame: Any, size: tuple[int, int] | None) -> np.ndarray:
    """A rendered frame as (H, W, 3) uint8, resized (bilinear) to `size` if it differs."""
    if frame is None:
        raise ValueError("render() returned None: make the env with render_mode='rgb_array'")
    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[-1] != 3:
        raise ValueError(
            f"render() must give an (H, W, 3) uint8 RGB frame, got {frame.dtype} {frame.shape}"
        )
    if size is None or frame.shape[:2] == size:
        return frame
    resized = Image.fromarray(frame).resize((size[1], size[0]), Image.Resampling.BILINEAR)
    return np.asarray(resized, dtype=np.uint8)


def select_camera(env: gym.Env, camera: Camera) -> None:
    """Render `env` from `camera` (an id or a name), for the MuJoCo envs that allow it.

    Gymnasium's MuJoCo envs (`mujoco_renderer`) and `tadpole.actor.envs.TadpoleEnv` do;
    for any other env, ValueError: choose the camera where the env is made.
    """
    base = env.unwrapped
    renderer = getattr(base, "mujoco_renderer", None)
    if renderer is not None:  # gymnasium.envs.mujoco.MujocoEnv
        renderer.camera_id = _camera_id(base.model, camera)  # type: ignore[attr-defined]
        return
    sim = getattr(base, "sim", None)
    if sim is not None and hasattr(base, "camera"):  # tadpole.actor.envs.TadpoleEnv
        base.camera = _camera_id(sim.model, camera)  # type: ignore[attr-defined]
        return
    raise ValueError(
        f"{type(base).__name__} has no camera to choose; pass camera=None and choose the view "
        "where the env is made"
    )


def _camera_id(model: Any, camera: Camera) -> int:
    """A MuJoCo camera id from an id (-1: the free camera) or a name."""
    if isinstance(camera, str):
        import mujoco

        cid = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera))
        if cid < 0:
            names = [
                mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)
            ]
            raise ValueError(f"no camera named {camera!r}; the model has {names}")
        return cid
    if isinstance(camera, bool) or not isinstance(camera, int) or not -1 <= camera < model.ncam:
        raise ValueError(f"camera must be a name or an id in [-1, {model.ncam}), got {camera!r}")
    return camera


class _Settings:
    """The arguments both wrappers share, validated once."""

    def __init__(
        self,
        prompt: str,
        client: FrameScorer,
        mode: Mode,
        weight: float,
        size: Size | None,
        seed: int,
        score_options: Mapping[str, Any] | None,
        noise_level: NoiseLevel = "episode",
    ):
        if not isinstance(prompt, str) or not prompt.strip():
            raise ValueError("prompt must be a non-empty string")
        if mode not in ("replace", "add"):
            raise ValueError(f"mode must be 'replace' or 'add', got {mode!r}")
        if not math.isfinite(weight):
            raise ValueError(f"weight must be finite, got {weight}")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        self.prompt = prompt
        self.client = client
        self.mode = mode
        self.weight = float(weight)
        self.size = frame_size(size)
        if noise_level not in ("episode", "frame"):
            raise ValueError(f"noise_level must be 'episode' or 'frame', got {noise_level!r}")
        if "timestep_seeds" in (score_options or {}):
            raise ValueError(
                "score_options may not set timestep_seeds: the wrapper sends them "
                "(noise_level='episode'), or none (noise_level='frame')"
            )
        self.seed = seed
        self.score_options = dict(score_options or {})
        self.noise_level = noise_level

    def score(
        self, frames: np.ndarray, seeds: list[int], timestep_seeds: list[int]
    ) -> RewardResult:
        """One request for a (N, H, W, 3) batch; `timestep_seeds` are sent in episode mode."""
        t_seeds = timestep_seeds if self.noise_level == "episode" else None
        return self.client.score(
            frames, self.prompt, seeds, timestep_seeds=t_seeds, **self.score_options
        )

    def reward(self, gt: np.ndarray | float, text: np.ndarray | float) -> Any:
        """The reward the agent sees."""
        return self.weight * text if self.mode == "replace" else gt + self.weight * text


def _require_rgb_array(render_mode: str | None) -> None:
    if render_mode != "rgb_array":
        raise ValueError(
            f"the env renders {render_mode!r}; TADPoLe rewards need render_mode='rgb_array'"
        )


class TadpoleReward(gym.Wrapper):
    """One env's reward from the text reward of its rendered frames (one request per step).

    `mode="replace"`: reward = weight * text reward; `"add"`: env reward + weight * text
    reward. `camera` (id or name) picks the view where the env supports it (MuJoCo envs);
    `size` (int or (height, width)) resizes frames that render at another size. `seed` seeds
    the per-frame noise (see the module docstring); `noise_level` draws t once per episode
    ("episode", the default and the authors' draw) or per frame ("frame"); `score_options` go
    to every `score` call (`noise_range`, `w_align`, `w_rec`, `noise_samples`, `timeout_s`).
    """

    def __init__(
        self,
        env: gym.Env,
        prompt: str,
        client: FrameScorer,
        *,
        mode: Mode = "replace",
        weight: float = 1.0,
        camera: Camera | None = None,
        size: Size | None = None,
        seed: int = 0,
        score_options: Mapping[str, Any] | None = None,
        noise_level: NoiseLevel = "episode",
    ):
        super().__init__(env)
        _require_rgb_array(env.render_mode)
        self.settings = _Settings(
            prompt, client, mode, weight, size, seed, score_options, noise_level
        )
        if camera is not None:
            select_camera(env, camera)
        self.episode = -1
        self.episode_step = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the env; the next step is step 0 of the next episode."""
        obs, info = self.env.reset(seed=seed, options=options)
        self.episode += 1
        self.episode_step = 0
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step, render, score the frame; the reward is the text reward (replace or add)."""
        if self.episode < 0:
            raise RuntimeError("call reset() before step()")
        obs, gt_reward, terminated, truncated, info = self.env.step(action)
        frame = prepare_frame(self.env.render(), self.settings.size)
        seed = frame_seed(self.settings.seed, 0, self.episode, self.episode_step)
        t_seed = timestep_seed(self.settings.seed, 0, self.episode)
        result = self.settings.score(frame[None], [seed], [t_seed])  # (1, H, W, 3)
        self.episode_step += 1
        text = float(result.rewards[0])
        info = {
            **info,
            "gt_reward": float(gt_reward),
            "text_reward": text,
            "align": float(result.align[0]),
            "rec": float(result.rec[0]),
            "reward_seed": seed,
        }
        if self.settings.noise_level == "episode":
            info["timestep_seed"] = t_seed
        if result.rec_negative.size:  # the contrastive variant
            info["rec_negative"] = float(result.rec_negative[0])
        return obs, self.settings.reward(float(gt_reward), text), terminated, truncated, info


class TadpoleVectorReward(VectorWrapper):
    """`TadpoleReward` for a vector env: the N sub-env frames of a step go in ONE request.

    The vector env's `render()` must give the N frames (`SyncVectorEnv` and `AsyncVectorEnv`
    of rgb_array envs do). Autoreset: with gymnasium's default NEXT_STEP mode, the step that
    resets a finished sub-env is not a transition; that sub-env keeps the env's reward (0), is
    not scored, and has `info["_text_reward"][i] == False`. SAME_STEP mode is refused (its
    render shows the next episode, not the frame that ended this one). `camera` needs a
    `SyncVectorEnv` (its sub-envs are in this process); `info` arrays follow gymnasium's vector
    convention, each key with its `_key` mask.
    """

    def __init__(
        self,
        env: VectorEnv,
        prompt: str,
        client: FrameScorer,
        *,
        mode: Mode = "replace",
        weight: float = 1.0,
        camera: Camera | None = None,
        size: Size | None = None,
        seed: int = 0,
        score_options: Mapping[str, Any] | None = None,
        noise_level: NoiseLevel = "episode",
    ):
        super().__init__(env)
        _require_rgb_array(env.render_mode)
        self.autoreset_mode = AutoresetMode(
            env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        )
        if self.autoreset_mode == AutoresetMode.SAME_STEP:
            raise ValueError(
                "autoreset_mode SAME_STEP renders the next episode's first frame in place of "
                "the last one; use NEXT_STEP (the default) or DISABLED"
            )
        self.settings = _Settings(
            prompt, client, mode, weight, size, seed, score_options, noise_level
        )
        if camera is not None:
            sub_envs = getattr(env.unwrapped, "envs", None)
            if sub_envs is None:
                raise ValueError("camera= needs a SyncVectorEnv; choose it in each sub-env")
            for sub in sub_envs:
                select_camera(sub, camera)
        n = self.num_envs
        self.episodes = np.full(n, -1, np.int64)
        self.episode_steps = np.zeros(n, np.int64)
        self._resetting = np.zeros(n, bool)  # NEXT_STEP: these sub-envs reset on the next step

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset all sub-envs, or those in `options["reset_mask"]`."""
        mask = None if options is None else options.get("reset_mask")  # read first: reset pops it
        which = np.ones(self.num_envs, bool) if mask is None else np.array(mask, bool)
        obs, info = self.env.reset(seed=seed, options=options)
        self.episodes[which] += 1
        self.episode_steps[which] = 0
        self._resetting[which] = False
        return obs, info

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        """Step all sub-envs, render them, score the N frames in one request."""
        if (self.episodes < 0).any():
            raise RuntimeError("call reset() before step()")
        obs, gt_rewards, terminations, truncations, info = self.env.step(actions)
        resetting = self._resetting.copy()
        self.episodes[resetting] += 1
        self.episode_steps[resetting] = 0
        scored = np.flatnonzero(~resetting)
        n = self.num_envs
        gt = np.asarray(gt_rewards, dtype=np.float64)  # (N,)
        terms = {k: np.full(n, np.nan) for k in ("text_reward", "align", "rec")}  # (N,) each
        seeds = np.zeros(n, np.uint64)
        rewards = gt.copy()
        if scored.size:
            frames = self._frames(scored)  # (M, H, W, 3)
            seeds[scored] = [
                frame_seed(
                    self.settings.seed, int(i), int(self.episodes[i]), int(self.episode_steps[i])
                )
                for i in scored
            ]
            t_seeds = [
                timestep_seed(self.settings.seed, int(i), int(self.episodes[i])) for i in scored
            ]
            result = self.settings.score(frames, [int(s) for s in seeds[scored]], t_seeds)
            if self.settings.noise_level == "episode":
                terms["timestep_seed"] = np.zeros(n, np.uint64)
                terms["timestep_seed"][scored] = t_seeds
            self.episode_steps[scored] += 1
            terms["text_reward"][scored] = result.rewards
            terms["align"][scored] = result.align
            terms["rec"][scored] = result.rec
            if result.rec_negative.size:  # the contrastive variant
                terms["rec_negative"] = np.full(n, np.nan)
                terms["rec_negative"][scored] = result.rec_negative
            rewards[scored] = self.settings.reward(gt[scored], terms["text_reward"][scored])
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._resetting = np.logical_or(terminations, truncations)
        mask = np.zeros(n, bool)
        mask[scored] = True
        info = {**info, "gt_reward": gt, "_gt_reward": np.ones(n, bool)}
        for key, values in {**terms, "reward_seed": seeds}.items():
            info[key], info[f"_{key}"] = values, mask
        return obs, rewards, terminations, truncations, info

    def _frames(self, which: np.ndarray) -> np.ndarray:
        """The rendered frames of sub-envs `which`, as one (M, H, W, 3) batch."""
        rendered = self.env.render()
        if rendered is None or len(rendered) != self.num_envs:
            got = None if rendered is None else len(rendered)
            raise ValueError(f"render() must give {self.num_envs} frames, got {got}")
        frames = [prepare_frame(rendered[i], self.settings.size) for i in which]
        shapes = {f.shape for f in frames}
        if len(shapes) > 1:
            raise ValueError(f"sub-env frames differ in size {sorted(shapes)}; pass size=")
        return np.stack(frames)


Delivery = Literal["delayed", "episode_end"]


class TadpoleVideoReward(gym.Wrapper):
    """Video-TADPoLe rewards for one env: each frame streamed once to one session per episode.

    Step t's text reward is the mean over the sliding windows of `n` frames that contain the
    frame rendered after step t, so it is known only once the last such window was scored:
    `n - 1` to `n + stride - 2` steps later, and at the episode's end for its last steps.

    - `delivery="delayed"`: each step returns `weight *` the text rewards that became final
      during it (summed), so an episode's return is the sum of its per-step text rewards;
      `info["final_rewards"]` lists the `(step, reward)` pairs delivered at this step.
    - `delivery="episode_end"`: every step returns 0 except the episode's last, which returns
      `weight *` the whole text return.

    Either way the episode's last step (terminated or truncated) ends the session and carries
    `info["text_rewards"]`, the (T,) per-step array. `mode="add"` adds the env's own reward at
    every step; it is always in `info["gt_reward"]`. The client must offer
    `video_session(prompt, n, stride, **options)` (`RewardClient` does); the server needs
    `tadpole serve --video-scorer ...`. Episode e is streamed with seed `video_seed(seed, 0, e)`.

    `alignment="reset"` (the authors' windows, the default) streams the reset frame o_0 first,
    at `reset()`, so the first window is o_0 .. o_{n-1}; `"step"` starts at the frame after
    step 0 (o_0 unused). Either way step t's reward is at index t.
    """

    def __init__(
        self,
        env: gym.Env,
        prompt: str,
        client: Any,
        *,
        n: int,
        stride: int,
        mode: Mode = "replace",
        weight: float = 1.0,
        delivery: Delivery = "delayed",
        camera: Camera | None = None,
        size: Size | None = None,
        seed: int = 0,
        session_options: Mapping[str, Any] | None = None,
        alignment: Alignment = "reset",
    ):
        super().__init__(env)
        _require_rgb_array(env.render_mode)
        self.settings = _Settings(prompt, client, mode, weight, size, seed, None)
        if delivery not in ("delayed", "episode_end"):
            raise ValueError(f"delivery must be 'delayed' or 'episode_end', got {delivery!r}")
        if alignment not in ("reset", "step"):
            raise ValueError(f"alignment must be 'reset' or 'step', got {alignment!r}")
        self.alignment = alignment
        if not hasattr(client, "video_session"):
            raise TypeError("the client has no video_session(); use tadpole.client.RewardClient")
        if camera is not None:
            select_camera(env, camera)
        self.n, self.stride, self.delivery = n, stride, delivery
        self.session_options = dict(session_options or {})
        from tadpole.protos import video_pb2

        if "alignment" in video_pb2.VideoStart.DESCRIPTOR.fields_by_name:
            self.session_options.setdefault("alignment", alignment)
        self.episode = -1
        self._session: Any = None

    def _close_session(self) -> None:
        if self._session is not None:
            self._session.close()  # an unfinished episode's session is cancelled and freed
            self._session = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the env and open the next episode's session."""
        self._close_session()
        obs, info = self.env.reset(seed=seed, options=options)
        self.episode += 1
        client: Any = self.settings.client
        self._session = client.video_session(
            self.settings.prompt,
            self.n,
            self.stride,
            seed=video_seed(self.settings.seed, 0, self.episode),
            **self.session_options,
        )
        if self.alignment == "reset":  # o_0 opens the first window
            self._session.send(prepare_frame(self.env.render(), self.settings.size))
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step, render, stream the frame; the reward is what became final (see the class)."""
        if self._session is None:
            raise RuntimeError("call reset() before step()")
        obs, gt_reward, terminated, truncated, info = self.env.step(action)
        frame = prepare_frame(self.env.render(), self.settings.size)
        finals = self._session.send(frame, wait=self.delivery == "delayed")
        info = {**info, "gt_reward": float(gt_reward)}
        if terminated or truncated:
            finals += self._session.end()
            info["text_rewards"] = self._session.rewards()
            self._close_session()
        if self.delivery == "delayed":
            text = float(sum(r for _, r in finals))
            info["final_rewards"] = finals
        else:
            done = "text_rewards" in info
            text = float(info["text_rewards"].sum(dtype=np.float64)) if done else 0.0
        return obs, self.settings.reward(float(gt_reward), text), terminated, truncated, info

    def close(self) -> None:
        self._close_session()
        super().close()
