"""The Learner: the TD-MPC agent, its replay buffer, the episode log and the counters, and what
is done with them (ingest, plan, train, checkpoint, resume), thread-safe. Its gRPC face is
`tadpole.learner.servicer`, its process `tadpole.learner.process`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

import tadpole
from tadpole.common.episodes import Episode
from tadpole.common.normalization import RewardStats
from tadpole.common.threads import configure_torch
from tadpole.learner import budget
from tadpole.learner.checkpoints import (
    CHECKPOINT,
    _checkpoint_versions,
    _fsync_dir,
    _write_synced,
    latest_checkpoint,
)
from tadpole.learner.config import LearnConfig
from tadpole.learner.episode_log import EpisodeLog
from tadpole.learner.evaluations import EVAL_CSV, Evaluations
from tadpole.learner.metrics import _MetricsWriter, _Rate
from tadpole.learner.replay import ReplayBuffer
from tadpole.learner.tdmpc import TDMPC, load_checkpoint, save_checkpoint
from tadpole.learner.validate import EpisodeCheck

log = logging.getLogger(__name__)


@dataclass
class _ActItem:
    actor_id: str
    states: np.ndarray  # (N, obs_dim) float32
    env_ids: list[int]
    first: list[bool]
    explore: bool
    eval: bool


class Learner:
    """The TD-MPC agent, its replay buffer, the episode log and the counters; thread-safe."""

    def __init__(self, config: LearnConfig):
        from tadpole.common.tasks import task_sizes

        self.config = config
        self.run_dir = Path(config.run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        sizes = task_sizes(config.task)  # the task table: no env (no MuJoCo) needed
        if sizes is not None:
            self.obs_dim, self.action_dim = sizes.obs_dim, sizes.action_dim
            self.episode_steps = config.episode_steps or sizes.episode_steps
            self.prompt = config.prompt or ""  # "": each actor uses the task's default prompt
        else:  # a suite task outside the table: only a built env knows its sizes
            from tadpole.actor.envs import make_env

            env = make_env(config.task)
            obs_shape, action_shape = env.observation_space.shape, env.action_space.shape
            assert obs_shape is not None and action_shape is not None  # Box spaces
            self.obs_dim, self.action_dim = int(obs_shape[0]), int(action_shape[0])
            self.episode_steps = config.episode_steps or int(env.max_episode_steps)
            self.prompt = config.prompt or env.default_prompt
            env.close()
        self.cfg = config.tdmpc()
        self.threads = configure_torch(config.threads or None)  # (intra, inter-op, from where)
        torch.manual_seed(config.seed)
        self.device = torch.device(config.device)
        self.agent = TDMPC(
            self.cfg, self.obs_dim, self.action_dim, device=config.device, seed=config.seed
        )
        self.replay = ReplayBuffer(
            self.cfg,
            self.obs_dim,
            self.action_dim,
            episode_length=self.episode_steps,
            device=config.device,
            seed=config.seed,
        )
        self._lock = threading.RLock()  # the model, the replay buffer and the counters
        self._new_data = threading.Condition(self._lock)
        # Acting never takes the lock: it plans from a frozen copy of the model that the
        # training thread swaps in after each update, with its own generator (one plan at a
        # time: the Act batcher has one worker).
        self._plan_generator = torch.Generator(device=self.device).manual_seed(config.seed + 2)
        self._planner = self.agent.planner(self._plan_generator)
        self._rng = np.random.default_rng(config.seed + 7919)
        self.reward_stats = RewardStats()
        """The run's text-reward statistics, for `reward_norm` (in every checkpoint)."""
        self._plans: dict[tuple[str, int], torch.Tensor] = {}
        self.env_steps = 0
        self.acted_steps = 0  # training Act rows served: the actors' env steps as they step
        self.past_budget = 0  # training episodes logged once train_steps were in: not trained on
        self.updates = 0
        self.log_records = 0
        self._ckpt_steps = 0
        self._plan_version = 0
        self._last_losses: dict[str, float] = {}
        self._rate = _Rate()
        self.check = EpisodeCheck(config.task, self.obs_dim, self.action_dim, self.episode_steps)
        self.log = EpisodeLog(self.run_dir / "episodes.log", fsync=config.fsync)
        self._resume()
        self._metrics = _MetricsWriter(self.run_dir, config.tensorboard)
        self.evaluations = Evaluations(
            self.run_dir / EVAL_CSV, self.cfg.eval_freq, self.cfg.eval_episodes, self.env_steps
        )
        self._write_config()

    # --- durability -------------------------------------------------------------------------

    def _write_config(self) -> None:
        doc = {
            "learn": dataclasses.asdict(self.config),
            "tdmpc": dataclasses.asdict(self.cfg),
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "episode_steps": self.episode_steps,
            "prompt": self.prompt,
            "version": tadpole.__version__,
        }
        (self.run_dir / "learner.json").write_text(json.dumps(doc, indent=2) + "\n")

    def _resume(self) -> None:
        """Rebuild the replay buffer from the log and the agent from the newest checkpoint."""
        found = latest_checkpoint(self.run_dir)
        ckpt = found or self.run_dir / CHECKPOINT
        meta: dict[str, Any] = {}
        if found is not None:
            meta = json.loads((found / "learner.json").read_text())
        at_checkpoint = int(meta.get("log_records", 0))
        # the checkpoint's replay was filled under its step budget: refill it the same way
        then = int(meta.get("train_steps", self.cfg.train_steps))
        loaded = False
        for i, ep in self.log.replay(self.check):  # refused records: quarantined, skipped
            if i >= at_checkpoint and meta and not loaded:
                self._load_checkpoint(ckpt, meta)
                loaded = True
            self.log_records = i  # the records before this one, quarantined ones included
            self._ingest(ep, then if i < at_checkpoint else self.cfg.train_steps)
        self.log_records = self.log.records
        if meta and not loaded:
            if self.log_records != at_checkpoint:
                raise RuntimeError(
                    f"{ckpt} was written after {at_checkpoint} logged episodes, but the log "
                    f"holds {self.log_records}: the episode log is not this checkpoint's"
                )
            self._load_checkpoint(ckpt, meta)
        self.acted_steps = self.env_steps  # the actors' steps count on from what the log holds
        if self.log_records:
            log.info(
                "resumed %s: %d episodes, %d env steps, %d updates",
                self.run_dir,
                self.log_records,
                self.env_steps,
                self.updates,
            )

    def _load_checkpoint(self, ckpt: Path, meta: dict[str, Any]) -> None:
        load_checkpoint(ckpt / "agent", self.agent, self.replay)
        self.updates = int(meta["updates"])
        self._ckpt_steps = int(meta["env_steps"])
        self._rng.bit_generator.state = meta["act_rng"]
        if "reward_stats" in meta:
            self.reward_stats = RewardStats.from_state(meta["reward_stats"])
        if "plan_generator" in meta:
            state = torch.tensor(meta["plan_generator"], dtype=torch.uint8)
            self._plan_generator.set_state(state)
        self._planner = self.agent.planner(self._plan_generator)
        self._plan_version = self.updates

    def checkpoint(self) -> Path:
        """Write a checkpoint; the switch to it is one atomic rename, so a kill at any point
        leaves the previous checkpoint or the new one, whole (see `latest_checkpoint`).

        RUN_DIR/checkpoint-N/ holds version N; RUN_DIR/checkpoint is a symlink to the newest
        one (for people and tools; resume does not need it). Older versions are removed once
        the new one is in place.
        """
        with self._lock:
            tmp = self.run_dir / f"{CHECKPOINT}.tmp"
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir()
            save_checkpoint(tmp / "agent", self.agent, self.replay)
            meta = {
                "updates": self.updates,
                "env_steps": self.env_steps,
                "log_records": self.log_records,
                "train_steps": self.cfg.train_steps,  # the budget the replay was filled under
                "act_rng": self._rng.bit_generator.state,
                "plan_generator": self._plan_generator.get_state().tolist(),
                "reward_stats": self.reward_stats.state(),
                "time": time.time(),
            }
            _write_synced(tmp / "learner.json", json.dumps(meta) + "\n")
            versions = _checkpoint_versions(self.run_dir)
            number = max(versions, default=0) + 1
            target = self.run_dir / f"{CHECKPOINT}-{number:06d}"
            os.rename(tmp, target)  # the switch: from here on, resume finds this version
            _fsync_dir(self.run_dir)
            link, pointer = self.run_dir / f"{CHECKPOINT}.link", self.run_dir / CHECKPOINT
            link.unlink(missing_ok=True)
            os.symlink(target.name, link)
            if pointer.is_dir() and not pointer.is_symlink():  # a run from before versions
                shutil.rmtree(pointer)
            os.replace(link, pointer)
            _fsync_dir(self.run_dir)
            for old in versions:
                shutil.rmtree(self.run_dir / f"{CHECKPOINT}-{old:06d}", ignore_errors=True)
            self._ckpt_steps = self.env_steps
            return target

    # --- episodes ---------------------------------------------------------------------------

    def _ingest(self, ep: Episode, train_steps: int | None = None) -> None:
        """Count a logged episode and, unless it is an evaluation one, add it to the replay:
        as much of it as the step budget takes (`budget.fit`; the log keeps it whole)."""
        self.log_records += 1
        if ep.eval:
            return
        if ep.obs.shape[1] != self.obs_dim or ep.action.shape[1] != self.action_dim:
            return  # refused at upload; never in a healthy log
        limit = self.cfg.train_steps if train_steps is None else train_steps
        fitted = budget.fit(ep, self.env_steps, limit)
        if fitted is None:  # the budget is full: logged (delivered), not trained on
            self.past_budget += 1
            return
        ep = fitted
        self.replay.add_episode(ep.obs, ep.action, self._normalized_reward(ep))
        self.env_steps += ep.steps

    def _normalized_reward(self, ep: Episode) -> np.ndarray:
        """The reward the replay trains on: the episode's, or with `reward_norm` its text
        reward rescaled by the run's statistics (this episode's included) plus its bonus."""
        norm = self.config.reward_norm
        if norm == "none":
            return ep.reward
        self.reward_stats.update(ep.text_reward)
        bonus = ep.reward.astype(np.float64) - ep.text_reward  # success bonus per step
        return (self.reward_stats.apply(ep.text_reward, norm) + bonus).astype(np.float32)

    def put_episode(self, ep: Episode) -> tuple[bool, bool]:
        """Check `ep` (`EpisodeCheck`: EpisodeError, nothing stored), store it durably, then
        train on it. Returns (duplicate, request_eval)."""
        self.check(ep)
        with self._lock:
            if not self.log.append(ep):
                return True, False
            self._ingest(ep)
            if not self.acted_steps:  # actors that plan locally: count steps as they arrive
                self._rate.add(ep.steps if not ep.eval else 0)
            if ep.eval:
                self.evaluations.add(ep, self.env_steps, self.updates)
                request_eval = False
            else:
                request_eval = self.evaluations.after_train_episode(
                    ep.actor_id, self.env_steps, self.updates
                )
            self._new_data.notify_all()
        self._metrics.episode(self, ep)
        return False, request_eval

    # --- acting -----------------------------------------------------------------------------

    def act_batch(self, items: Sequence[_ActItem]) -> list[tuple[np.ndarray, bool]]:
        """Plan for every state of every request in one MPPI call per mode (explore/eval)."""
        out: list[tuple[np.ndarray, bool] | None] = [None] * len(items)
        seeding = self.env_steps < self.cfg.seed_steps  # no lock: acting never waits on training
        groups: dict[bool, list[int]] = {}
        for i, item in enumerate(items):
            if not item.eval:  # each row is one env step an actor is taking now
                self.acted_steps += item.states.shape[0]
                self._rate.add(item.states.shape[0])
            if seeding and not item.eval:
                n = item.states.shape[0]
                actions = self._rng.uniform(-1, 1, (n, self.action_dim)).astype(np.float32)
                out[i] = (actions, True)
                for env_id in item.env_ids:
                    self._plans.pop((item.actor_id, env_id), None)
            else:
                groups.setdefault(item.eval or not item.explore, []).append(i)
        for eval_mode, idx in groups.items():
            for i, actions in zip(idx, self._plan([items[i] for i in idx], eval_mode), strict=True):
                out[i] = (actions, False)
        return [o for o in out if o is not None]

    def _plan(self, items: Sequence[_ActItem], eval_mode: bool) -> list[np.ndarray]:
        keys = [(it.actor_id, e) for it in items for e in it.env_ids]
        firsts = [f for it in items for f in (it.first or [False] * len(it.env_ids))]
        obs = torch.from_numpy(np.concatenate([it.states for it in items])).to(self.device)
        prev = [None if f else self._plans.get(k) for k, f in zip(keys, firsts, strict=True)]
        has_prev = torch.tensor([p is not None for p in prev], dtype=torch.bool)
        prev_mean = None
        if has_prev.any():  # rows planned before a horizon change start afresh
            shape = next(p for p in prev if p is not None).shape
            usable = [p is not None and p.shape == shape for p in prev]
            zeros = torch.zeros(shape, device=self.device)
            rows = [
                p if p is not None and ok else zeros for p, ok in zip(prev, usable, strict=True)
            ]
            prev_mean = torch.stack(rows)
            has_prev = torch.tensor(usable, dtype=torch.bool)
        with torch.no_grad():  # the planner is a snapshot: training goes on meanwhile
            actions, mean = self._planner.plan(
                obs,
                step=self.env_steps,
                eval_mode=eval_mode,
                prev_mean=prev_mean,
                has_prev=has_prev,
            )
        for k, m in zip(keys, mean, strict=True):
            self._plans[k] = m
        actions_np = actions.float().cpu().numpy()
        splits = np.cumsum([len(it.env_ids) for it in items])[:-1]
        return list(np.split(actions_np, splits))

    # --- training ---------------------------------------------------------------------------

    def updates_due(self) -> int:
        """Updates owed and not done yet (none past train_steps, none within seeding)."""
        if not self.config.train:
            return 0
        c = self.cfg
        owed = budget.promised_updates(self.env_steps, c.train_steps, c.seed_steps,
                                       c.updates_per_step)  # fmt: skip
        return owed - self.updates

    @property
    def trained(self) -> bool:
        """The job's end: train_steps env steps are in and their updates are done."""
        c, per_step = self.cfg, self.cfg.updates_per_step if self.config.train else 0.0
        return budget.trained(self.env_steps, self.updates, c.train_steps, c.seed_steps, per_step)

    def train_step(self) -> dict[str, float]:
        with self._lock:
            losses = self.agent.update(self.replay, step=self.env_steps)
            self._planner = self.agent.planner(self._plan_generator)  # swapped between updates
            self.updates += 1
            self._plan_version = self.updates
            self._last_losses = losses
        self._rate.update()
        return losses

    def maybe_checkpoint(self) -> None:
        if self.env_steps - self._ckpt_steps >= self.config.checkpoint_every:
            self.checkpoint()

    def wait_for_data(self, timeout: float) -> None:
        with self._new_data:
            if self.updates_due() <= 0:
                self._new_data.wait(timeout)

    @property
    def weights_version(self) -> int:
        """The version of the model that plans: the update count when it was swapped in."""
        return self._plan_version

    def wake(self) -> None:
        """Wake the training thread (at shutdown)."""
        with self._new_data:
            self._new_data.notify_all()

    def status(self) -> dict[str, float]:
        with self._lock:
            return {
                "env_steps": self.env_steps,
                "updates": self.updates,
                "episodes": self.log_records,
                "env_steps_per_s": self._rate.steps_per_s(),
                "updates_per_s": self._rate.updates_per_s(),
                **self._last_losses,
            }

    def close(self) -> None:
        self.evaluations.close()
        self._metrics.close()
        self.log.close()
