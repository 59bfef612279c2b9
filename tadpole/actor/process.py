"""The actor process (`tadpole actor`): K envs in lockstep, one reward request and one act
request per agent step, complete episodes shipped to the learner exactly once.

Each agent step: ONE Act request with the K states (-> K actions), K env steps, renders of
every camera of every env, and ONE Score request with all K*V frames. A frame's reward seed
comes from (seed, actor id, episode, step, view) alone, so a step whose reward request failed
is retried with the same seeds and gets the same rewards; nothing is skipped. A step's text
reward is the mean over its views (each view's reward is kept too).

Episodes run in rounds: the K envs start together and the round ends when all have finished.
A complete round's episodes go to an outbox that a background thread sends in order, one
PutEpisode at a time, keeping each episode until its EpisodeAck arrives (a duplicate ack means
the learner already had it: delivered). Failed calls are retried with capped exponential
backoff and jitter, so the actor rides out restarts of the reward server and of the learner.
A new round starts only when its episodes fit in the backlog (`max_backlog`); otherwise the
actor pauses and says why. SIGINT/SIGTERM drop the round in flight (never half-sent), wait up
to `flush_timeout_s` for the outbox to drain, and exit 0.

`--learner none` needs no learner: actions are uniform random, chosen here, and episodes are
appended to `--output` (the learner log's records, `read_episodes` reads it back).

    python -m tadpole.actor.process --env cartpole-swingup --render-size 64 \
        --render-quality fast --reward-server 127.0.0.1:50051 --learner none --max-steps 50

Why this file is long: it is one job, the actor's lockstep round, and `Actor` is most of it:
act, step, render, score (image or video), retry with the same seeds and ship, over one
round's shared state; its links (`links`, `reward_link`, `learner_link`), sinks and config are
their own modules already.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import random
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tadpole.actor.config import ActorConfig
from tadpole.actor.learner_link import Actions, LearnerLink, Policy, RandomPolicy
from tadpole.actor.links import POLL_S, ActorError, Backoff, Retrier, Stopped, say, wait_future
from tadpole.actor.reward_link import RewardScorer, VideoEpisode, VideoLink, reward_client
from tadpole.actor.sinks import ActorStats, EpisodeFile, Outbox, read_episodes
from tadpole.actor.video import FrameExplainer, episode_noise_level
from tadpole.common.auth import TOKEN_ENV
from tadpole.common.episodes import Episode
from tadpole.common.scoring import FrameScorer
from tadpole.common.seeds import env_seed, frame_seed, reset_seed, timestep_seed, video_seed
from tadpole.common.signals import stop_on_signals
from tadpole.config import parse
from tadpole.protos import learner_pb2

__all__ = [
    "Actor",
    "ActorError",
    "Backoff",
    "Stopped",
    "run_from_config",
    "main",
    "read_episodes",
    "run",
]


# --- the actor ----------------------------------------------------------------------------------


@dataclass
class _Trace:
    """One env's episode so far."""

    episode: int
    obs: list[np.ndarray]
    action: list[np.ndarray] = field(default_factory=list)
    gt_reward: list[float] = field(default_factory=list)
    success: list[bool] = field(default_factory=list)
    view_rewards: list[np.ndarray] = field(default_factory=list)
    random_steps: int = 0
    weights_version: int = 0
    done: bool = False
    video: VideoEpisode | None = None  # --video: the episode's streaming session


@dataclass(frozen=True)
class _Step:
    """One lockstep step whose rewards may still be on their way."""

    active: list[int]  # the envs that stepped
    actions: Actions
    infos: list[dict[str, Any]]
    rewards: Future[np.ndarray] | None  # (A * V,) float32; None with --video


class Actor:
    """One actor process's work; `run()` once (it owns its envs and connections for that long)."""

    def __init__(self, config: ActorConfig, scorer: FrameScorer | None = None) -> None:
        """Builds the K envs (ValueError for an unknown task, camera or size).

        `scorer`: where rewards come from (default: a `RewardClient` for `reward_server`);
        an in-process `tadpole.common.scoring.InProcessScorer` needs no server. With
        `--video` it must also offer `video_session` (as `RewardClient` does).
        """
        from tadpole.actor.envs import make_env

        self.config = config
        self._given_scorer = scorer
        self.stats = ActorStats()
        self._rng = random.Random(env_seed(config.seed, config.actor_id, -1))
        self.envs = []
        try:
            for i in range(config.num_envs):
                self.envs.append(
                    make_env(
                        config.env,
                        seed=env_seed(config.seed, config.actor_id, i),
                        render_size=config.render_size,
                        cameras=config.camera_list,
                        action_repeat=config.action_repeat,
                        render_quality=config.render_quality,
                        noise_range=config.noise_range,
                        sky=config.sky or None,
                    )
                )
        except Exception:
            self._close_envs()
            raise
        env = self.envs[0]
        obs_shape, action_shape = env.observation_space.shape, env.action_space.shape
        assert obs_shape is not None and action_shape is not None  # Box spaces
        self.obs_dim, self.action_dim = int(obs_shape[0]), int(action_shape[0])
        self.views = len(env.cameras)
        if config.video and self.views != 1:
            self._close_envs()
            raise ValueError(
                f"--video scores one camera per env; --cameras gives {self.views} views"
            )
        self.video_window, self.video_stride = config.video_windowing()
        self.episode_steps = min(env.max_episode_steps, config.max_steps or env.max_episode_steps)
        self.prompt = config.prompt or env.default_prompt
        self.next_episode = config.first_episode
        self._done = threading.Event()
        self.scorer: RewardScorer | VideoLink | None = None  # while running
        self.link: LearnerLink | None = None  # while running, unless --learner none
        self._sink: Outbox | EpisodeFile | None = None
        self._flushed = False
        self._explainer: FrameExplainer | None = None  # --explain-videos, while running

    # --- setup ---

    def _connect(self, stop: threading.Event) -> tuple[Policy, Outbox | EpisodeFile]:
        """The action source and the episode sink this config asks for."""
        if self.config.local:
            policy = RandomPolicy(
                self.action_dim, env_seed(self.config.seed, self.config.actor_id, -2)
            )
            where = self.config.output or "nowhere (no --output)"
            say(f"no learner: uniform random actions; episodes go to {where}")
            return policy, EpisodeFile(self.config.output, self.stats)
        link = LearnerLink(self.config, self.action_dim, self._rng)
        self.link = link
        info = link.info(stop)
        self._check_learner(info)
        return link, Outbox(link, self.stats, self.config.max_backlog)

    def _check_learner(self, info: learner_pb2.LearnerInfo) -> None:
        """ActorError unless the learner trains this task with these sizes; takes its prompt."""
        c, where = self.config, f"the learner at {self.config.learner}"
        if info.task and info.task != c.env:
            raise ActorError(f"{where} trains {info.task!r}, this actor runs {c.env!r}")
        if info.obs_dim and info.obs_dim != self.obs_dim:
            raise ActorError(f"{where} expects obs_dim {info.obs_dim}, {c.env} has {self.obs_dim}")
        if info.action_dim and info.action_dim != self.action_dim:
            raise ActorError(
                f"{where} expects action_dim {info.action_dim}, {c.env} has {self.action_dim}"
            )
        if info.max_act_batch and c.num_envs > info.max_act_batch:
            raise ActorError(
                f"num_envs {c.num_envs} exceeds {where}'s max_act_batch {info.max_act_batch}"
            )
        if c.prompt is None and info.prompt:
            self.prompt = info.prompt
        elif c.prompt is not None and info.prompt and info.prompt != c.prompt:
            say(f"prompt {c.prompt!r} differs from {where}'s {info.prompt!r}", err=True)

    # --- the loop ---

    def run(self, stop: threading.Event | None = None) -> int:
        """Runs until `episodes` are done or `stop` is set; 0, or 1 after a fatal error."""
        stop = stop or threading.Event()
        c = self.config
        scorer: RewardScorer | VideoLink | None = None
        sink: Outbox | EpisodeFile | None = None
        reporter = threading.Thread(target=self._report, name="tadpole-progress", daemon=True)
        try:
            client: Any = self._given_scorer
            owned = client is None
            if client is None:
                client = reward_client(c)
            policy, sink = self._connect(stop)  # the learner may set the prompt
            close = client.close if owned else None
            if c.video:
                if not hasattr(client, "video_session"):
                    raise ActorError("--video needs a scorer with video_session()")
                scorer = VideoLink(
                    c, self._rng, client, self.prompt, self.video_window, self.video_stride,
                    alignment=c.video_alignment, close=close,
                )  # fmt: skip
                rewards = f"video windows n={self.video_window} stride={self.video_stride}"
            else:
                scorer = RewardScorer(c, self._rng, client, close=close)
                rewards = f"{self.views} view(s)"
            self.scorer = scorer
            if c.explain_videos:
                retrier = Retrier(f"reward server {c.reward_server}", c, self._rng)
                try:
                    self._explainer = FrameExplainer(
                        client, retrier, self.prompt, c.reward_timeout_s, stop
                    )
                except ValueError as e:
                    raise ActorError(str(e)) from None
            say(
                f"{c.actor_id}: {c.num_envs} x {c.env}, prompt {self.prompt!r}, "
                f"{self.episode_steps} steps per episode, {rewards}, sky {self.envs[0].sky}, "
                f"reward server {c.reward_server}, learner {c.learner}"
            )
            self._sink = sink
            reporter.start()
            while (c.episodes is None or self.stats.episodes < c.episodes) and not stop.is_set():
                n = (
                    c.num_envs
                    if c.episodes is None
                    else min(c.num_envs, c.episodes - self.stats.episodes)
                )
                self._wait_for_room(sink, n, stop)
                evaluate = self._eval_round(sink)
                try:
                    traces, frames = self._round(n, evaluate, policy, scorer, sink, stop)
                except Stopped:
                    break
                self._finish_round(traces, frames, evaluate, sink)
            self._flush(sink)
            sink.check()  # an episode the learner refused while the backlog drained
            return 0
        except Stopped:
            if sink is not None:
                self._flush(sink)
            return 0
        except ActorError as e:
            say(f"error: {e}", err=True)
            return 1
        finally:
            self._done.set()
            self._shutdown(sink, scorer)

    def _eval_round(self, sink: Outbox | EpisodeFile) -> bool:
        """Whether the next round evaluates: --eval-only, --eval-every, or the learner asked."""
        c = self.config
        every = c.eval_every is not None and (self.stats.rounds + 1) % c.eval_every == 0
        asked = sink.eval_requested.is_set()
        sink.eval_requested.clear()
        return c.eval_only or every or asked

    def _wait_for_room(self, sink: Outbox | EpisodeFile, n: int, stop: threading.Event) -> None:
        """Pauses (and says why) until n more episodes fit in the unacknowledged backlog."""
        sink.check()
        if sink.has_room(n):
            return
        started = time.monotonic()
        self.stats.pause_reason = (
            f"{len(sink)} episodes await the learner's acknowledgement (max_backlog "
            f"{self.config.max_backlog})"
        )
        if isinstance(sink, Outbox) and sink.link.put_retries.last_error:
            self.stats.pause_reason += f"; last learner error: {sink.link.put_retries.last_error}"
        self.stats.paused = True
        say(f"paused: {self.stats.pause_reason}", err=True)
        try:
            while not sink.has_room(n):
                sink.check()
                if stop.is_set():
                    raise Stopped
                sink.wait(POLL_S)
        finally:
            self.stats.paused = False
        say(f"resumed after {time.monotonic() - started:.1f} s paused", err=True)

    def _reset(self, i: int, episode: int) -> np.ndarray:
        """Starts `episode` in env i, reset with the episode's own seed (its `Episode.seed`)."""
        seed = reset_seed(self.config.seed, self.config.actor_id, episode)
        obs, _ = self.envs[i].reset(seed=seed)
        return obs

    def _round(
        self,
        n: int,
        evaluate: bool,
        policy: Policy,
        scorer: RewardScorer | VideoLink,
        sink: Outbox | EpisodeFile,
        stop: threading.Event,
    ) -> tuple[list[_Trace], list[np.ndarray]]:
        """Runs one episode in each of the first n envs, in lockstep; Stopped drops it whole."""
        traces = [
            _Trace(self.next_episode + i, [self._reset(i, self.next_episode + i)]) for i in range(n)
        ]
        self.next_episode += n
        if isinstance(scorer, VideoLink):
            for i, t in enumerate(traces):
                seed = video_seed(self.config.seed, self.config.actor_id, t.episode)
                reset_frame = self.envs[i].render_views()[0]  # (H, W, 3): o_0
                t.video = scorer.episode(t.episode, seed, self.episode_steps, reset_frame)
        try:
            return self._steps(n, evaluate, policy, scorer, sink, traces, stop)
        finally:
            for t in traces:
                if t.video is not None:
                    t.video.close()

    def _steps(
        self,
        n: int,
        evaluate: bool,
        policy: Policy,
        scorer: RewardScorer | VideoLink,
        sink: Outbox | EpisodeFile,
        traces: list[_Trace],
        stop: threading.Event,
    ) -> tuple[list[_Trace], list[np.ndarray]]:
        """The lockstep loop of one round: act, step, render, score; then the rewards."""
        video = evaluate and bool(self.config.eval_dir)
        frames = [self.envs[0].render_views()[0]] if video else []
        pending: _Step | None = None
        for step in range(self.episode_steps):
            active = [i for i in range(n) if not traces[i].done]
            if not active:
                break
            if stop.is_set():
                raise Stopped
            sink.check()
            states = np.stack([traces[i].obs[-1] for i in active])  # (A, obs_dim)
            out = policy.act(
                states,
                active,
                [step == 0] * len(active),
                explore=not evaluate,
                eval=evaluate,
                stop=stop,
            )
            views, infos = [], []
            for row, i in enumerate(active):
                obs, _, terminated, truncated, info = self.envs[i].step(out.actions[row])
                traces[i].obs.append(obs)
                traces[i].done = terminated or truncated or step + 1 >= self.episode_steps
                infos.append(info)
                views.append(self.envs[i].render_views())  # (V, H, W, 3)
            scored: Future[np.ndarray] | None = None
            if isinstance(scorer, VideoLink):  # each frame streamed once, rewards come later
                for row, i in enumerate(active):
                    stream = traces[i].video
                    assert stream is not None
                    stream.send(views[row][0])
            else:
                batch = np.concatenate(views)  # (A * V, H, W, 3)
                seeds = [
                    frame_seed(self.config.seed, self.config.actor_id, traces[i].episode, step, v)
                    for i in active
                    for v in range(self.views)
                ]
                options: dict[str, Any] = {"noise_range": self.envs[0].noise_range}
                if self.config.noise_level == "episode":  # one t per episode (the authors')
                    options["timestep_seeds"] = [
                        timestep_seed(self.config.seed, self.config.actor_id, traces[i].episode)
                        for i in active
                        for _ in range(self.views)
                    ]
                scored = scorer.submit(batch, self.prompt, seeds, stop, **options)
            if pending is not None:  # the previous step was scored while these envs stepped
                self._settle(pending, traces, stop)
            pending = _Step(active, out, infos, scored)
            if video and active[0] == 0:  # env 0's first camera, for the eval video
                frames.append(views[0][0])
            self.stats.env_steps += len(active)
            self.stats.random_steps += len(active) * int(out.random)
        if pending is not None:
            self._settle(pending, traces, stop)
        for t in traces:  # --video: end each session; every step's reward is final then
            if t.video is not None:
                rewards = t.video.finish(stop)  # (T,)
                t.view_rewards = [rewards[k : k + 1] for k in range(len(rewards))]  # (1,) each
                self.stats.text_reward_sum += float(rewards.sum())
                self.stats.video_replays += t.video.replays
        return traces, frames

    def _settle(self, step: _Step, traces: list[_Trace], stop: threading.Event) -> None:
        """Waits for a step's rewards (image), then appends its transitions to the episodes.
        With --video the rewards are filled in when the episode's session ends."""
        rewards: np.ndarray | None = None
        if step.rewards is not None:
            rewards = wait_future(step.rewards, stop).reshape(len(step.active), self.views)
        for row, i in enumerate(step.active):
            view_rewards = None if rewards is None else rewards[row]  # (V,)
            self._record(traces[i], step.actions, row, view_rewards, step.infos[row])

    def _record(
        self, trace: _Trace, out: Actions, row: int, view_rewards: np.ndarray | None, info: dict
    ) -> None:
        """Appends one transition to an env's episode (its rewards too, when known)."""
        success = bool(info.get("success", 0.0))
        trace.action.append(out.actions[row])
        if view_rewards is not None:
            trace.view_rewards.append(view_rewards)
            self.stats.text_reward_sum += float(view_rewards.mean())
        trace.gt_reward.append(float(info["gt_reward"]))
        trace.success.append(success)
        trace.random_steps += int(out.random)
        trace.weights_version = out.weights_version

    def _episode(self, env_index: int, trace: _Trace, evaluate: bool) -> Episode:
        """A finished trace (every reward final) as an Episode."""
        from tadpole.actor.envs import step_reward

        f32 = np.float32
        view_rewards = np.stack(trace.view_rewards).astype(f32)  # (T, V)
        if len(view_rewards) != len(trace.action):
            raise ActorError(
                f"episode {trace.episode}: {len(view_rewards)} rewards for "
                f"{len(trace.action)} steps"
            )
        text = view_rewards.mean(axis=1)  # (T,)
        bonus = self.envs[0].success_bonus
        reward = [step_reward(float(x), s, bonus) for x, s in zip(text, trace.success, strict=True)]
        return Episode(
            actor_id=self.config.actor_id,
            episode=trace.episode,
            task=self.config.env,
            prompt=self.prompt,
            obs=np.stack(trace.obs).astype(f32),
            action=np.stack(trace.action).astype(f32),
            reward=np.asarray(reward, f32),
            text_reward=text,
            gt_reward=np.asarray(trace.gt_reward, f32),
            success=np.asarray(trace.success, np.bool_),
            view_rewards=view_rewards,
            eval=evaluate,
            seed=reset_seed(self.config.seed, self.config.actor_id, trace.episode),
            env_index=env_index,
            extra={
                "random_steps": float(trace.random_steps),
                "weights_version": float(trace.weights_version),
                **self._video_extra(trace),
            },
        )

    def _video_extra(self, trace: _Trace) -> dict[str, float]:
        """--video: the windows the rewards came from (n, stride, o_0 first or not) and how
        many times the episode was replayed to a new session."""
        if trace.video is None:
            return {}
        return {
            "video_window": float(self.video_window),
            "video_stride": float(self.video_stride),
            "video_reset_frame": float(trace.video.offset),
            "video_replays": float(trace.video.replays),
        }

    def _finish_round(
        self,
        traces: list[_Trace],
        frames: list[np.ndarray],
        evaluate: bool,
        sink: Outbox | EpisodeFile,
    ) -> None:
        """Hands a complete round's episodes to the sink; reports (and films) an eval round."""
        episodes = [self._episode(i, t, evaluate) for i, t in enumerate(traces)]
        for ep in episodes:
            sink.put(ep)
        self.stats.episodes += len(episodes)
        self.stats.rounds += 1
        self.stats.last_gt_return = float(np.mean([ep.gt_return for ep in episodes]))
        if evaluate:
            self.stats.eval_episodes += len(episodes)
            self._report_eval(episodes, frames)

    def _report_eval(self, episodes: list[Episode], frames: list[np.ndarray]) -> None:
        """Says the eval round's ground-truth return and success; writes env 0's video."""
        gt = [ep.gt_return for ep in episodes]
        success = sum(bool(ep.success[-1:].any()) for ep in episodes)  # last step (authors)
        text = float(np.mean([ep.text_return for ep in episodes]))
        where = ""
        if frames and self.config.eval_dir:
            from tadpole.actor.video import write_mp4

            name = f"{self.config.actor_id}-episode{episodes[0].episode:06d}.mp4"
            fps = self.config.video_fps or int(self.envs[0].metadata.get("render_fps", 30))
            try:
                path = write_mp4(Path(self.config.eval_dir) / name, np.stack(frames), fps)
            except (OSError, RuntimeError, subprocess.TimeoutExpired) as e:
                say(f"could not write the eval video {name}: {e}", err=True)
            else:
                self.stats.last_eval_video = str(path)
                where = f"; video {path}"
            if self._explainer is not None:
                where += self._explained_video(episodes[0].episode, frames, name, fps)
        first, last = episodes[0].episode, episodes[-1].episode
        which = f"episode {first}" if first == last else f"episodes {first}-{last}"
        spread = f" (min {min(gt):.2f}, max {max(gt):.2f})" if len(gt) > 1 else ""
        say(
            f"eval {which}: gt return {np.mean(gt):.2f}{spread}, success "
            f"{success}/{len(episodes)}, text return {text:.2f}{where}"
        )

    def _explained_video(self, episode: int, frames: list[np.ndarray], name: str, fps: int) -> str:
        """--explain-videos: writes `<eval_dir>/explained/<name>`, env 0's eval frames each with
        its strip at the episode's t (the reset frame takes step -1's seed), beside the plain
        video (what was scored, and what `tadpole prompts` reads); "; explained PATH" or ""."""
        from tadpole.actor.video import write_mp4

        c, explain = self.config, self._explainer
        assert explain is not None and c.eval_dir
        t_seed = timestep_seed(c.seed, c.actor_id, episode)
        level = episode_noise_level(t_seed, self.envs[0].noise_range)
        try:
            shown = [
                explain(frame, frame_seed(c.seed, c.actor_id, episode, k - 1), level)
                for k, frame in enumerate(frames)
            ]  # (H', W + 5R, 3) each
            path = write_mp4(Path(c.eval_dir) / "explained" / name, np.stack(shown), fps)
        except ActorError as e:
            say(f"no explained eval videos from now on: {e}", err=True)
            self._explainer = None
            return ""
        except (OSError, RuntimeError, subprocess.TimeoutExpired) as e:
            say(f"could not write the explained eval video {name}: {e}", err=True)
            return ""
        return f"; explained {path}"

    # --- progress and shutdown ---

    def _report(self) -> None:
        """Prints a progress line every `log_every_s` until the actor is done."""
        every = self.config.log_every_s
        if every <= 0:
            return
        last_t, last_steps, last_text = time.monotonic(), 0, 0.0
        while not self._done.wait(every):
            s = self.stats
            now, steps, text = time.monotonic(), s.env_steps, s.text_reward_sum
            rate = (steps - last_steps) / max(now - last_t, 1e-9)
            mean = (text - last_text) / (steps - last_steps) if steps > last_steps else math.nan
            backlog = ""
            if isinstance(self._sink, Outbox):
                backlog = (
                    f", backlog {len(self._sink)}/{self.config.max_backlog} (learner has "
                    f"{s.learner_env_steps} env steps)"
                )
            gt = "-" if math.isnan(s.last_gt_return) else f"{s.last_gt_return:.2f}"
            text_mean = "-" if math.isnan(mean) else f"{mean:.3f}"
            line = (
                f"{steps} env steps ({rate:.1f}/s), {s.episodes} episodes, "
                f"{s.delivered} delivered{backlog}, text reward {text_mean}/step, "
                f"last gt return {gt}"
            )
            if s.paused:
                line += f"; PAUSED: {s.pause_reason}"
            say(line)
            last_t, last_steps, last_text = now, steps, text

    def _flush(self, sink: Outbox | EpisodeFile) -> None:
        """Waits up to `flush_timeout_s` for the learner to acknowledge what is pending."""
        waiting = len(sink)
        if waiting:
            say(f"waiting up to {self.config.flush_timeout_s:g} s for {waiting} acknowledgement(s)")
        left = sink.flush(self.config.flush_timeout_s)
        self._flushed = True
        if left:
            say(f"{left} episode(s) were not acknowledged before shutdown", err=True)

    def _shutdown(
        self, sink: Outbox | EpisodeFile | None, scorer: RewardScorer | VideoLink | None
    ) -> None:
        """Stops the sender (after a fatal error: without waiting), closes connections, envs."""
        if sink is not None:
            left = sink.flush(0.0)
            if left and not self._flushed:
                say(f"{left} episode(s) were not acknowledged before shutdown", err=True)
        if scorer is not None:
            scorer.close()
        if self.link is not None:
            self.link.close()
        self._close_envs()
        s = self.stats
        say(f"stopped: {s.env_steps} env steps, {s.episodes} episodes, {s.delivered} delivered")

    def _close_envs(self) -> None:
        for env in self.envs:
            env.close()
        self.envs = []


def run(config: ActorConfig, stop: threading.Event | None = None) -> int:
    """Runs an actor until its episodes are done or `stop` is set. Exit status: 0 done or
    stopped, 1 a fatal error, 2 bad settings (each said on one line)."""
    try:
        actor = Actor(config)
    except ValueError as e:
        say(str(e), err=True)
        return 2
    return actor.run(stop)


def run_from_config(config: ActorConfig) -> int:
    """Runs the actor of the parsed flags; SIGINT/SIGTERM stop it cleanly."""
    token = os.environ.get(TOKEN_ENV) or None  # read once, here at the entry point
    config = dataclasses.replace(
        config,
        reward_token=config.reward_token if config.reward_token is not None else token,
        learner_token=config.learner_token if config.learner_token is not None else token,
    )
    stop = threading.Event()

    def on_signal(sig: signal.Signals) -> None:
        say(f"{sig.name}: finishing (the round in flight is dropped); signal again to quit at once")

    stop_on_signals(stop, on_signal=on_signal, second_quits=True)
    return run(config, stop)


def main(argv: list[str] | None = None) -> int:
    """`python -m tadpole.actor.process --env ... --reward-server ... --learner ...`."""
    logging.basicConfig(
        level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    argv = sys.argv[1:] if argv is None else argv
    return run_from_config(parse(ActorConfig, argv, prog="tadpole actor"))


if __name__ == "__main__":
    sys.exit(main())
