"""The learner process (`tadpole learn`): TD-MPC behind the LearnerService protocol.

- `Act` plans for every actor at once: requests from many actors are queued in the same
  `DynamicBatcher` the reward server uses and planned in one batched MPPI call. Each
  (actor, env) keeps its own warm-start plan. Until `seed_steps` environment steps have been
  received, training actions are uniform random (the official TD-MPC seeding). Planning
  never waits for training: it uses a frozen copy of the model that the training thread
  swaps in after every update (at most one update behind), with its own generator.
- `PutEpisode` appends the episode to the on-disk episode log (fsynced) and only then
  acknowledges it; an (actor, episode) pair already in the log is acknowledged as a duplicate
  and not stored again. Evaluation episodes are logged and reported but not trained on.
- Every `eval_freq` env steps an evaluation round asks actors (through the acks) for
  `eval_episodes` evaluation episodes; each round's success rate and episode count go to
  `eval.csv` (see `Evaluations`). No updates are made past `train_steps`.
- A training thread does `updates_per_step` gradient updates per environment step received,
  once `seed_steps` are in (so the first update pass catches up on the seed data, as the
  official loop does). Checkpoints (model, optimisers, schedules, counters, replay
  priorities, RNG state) are written every `checkpoint_every` env steps and at shutdown, as
  versioned folders switched to by one atomic rename (a kill at any point leaves a whole
  one). On start, a run folder with a log is resumed: the replay buffer is rebuilt from the
  log and the agent from the newest checkpoint, so a killed learner loses nothing it
  acknowledged. If the training thread dies, health turns NOT_SERVING and the process exits
  with code 1, for its supervisor to restart it.
- `--token` (or `TADPOLE_TOKEN`) and `--tls-cert/--tls-key` guard LearnerService as they
  guard the reward server (`tadpole.common.auth`); health stays open.
- Metrics go to `metrics.csv` and TensorBoard in the run folder.

`python -m tadpole.learner.process --task cartpole-swingup --run-dir runs/x` or `tadpole learn`.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import os
import shutil
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import torch

import tadpole
from tadpole.common.auth import TOKEN_ENV, read_tls_files, validate_token
from tadpole.common.batcher import DynamicBatcher
from tadpole.common.episodes import Episode, EpisodeError, decode_episode
from tadpole.common.grpc_server import GrpcServer, allow_open_from_env, check_bind, exit_now
from tadpole.common.status import InvalidRequest, NotReady, abort, deadline_of, time_left
from tadpole.common.threads import configure_torch
from tadpole.common.transport import Slots
from tadpole.config import from_args
from tadpole.learner import budget
from tadpole.learner.config import LearnConfig, build_parser
from tadpole.learner.config import apply_overrides as apply_overrides  # re-exported
from tadpole.learner.episode_log import EpisodeLog
from tadpole.learner.replay import ReplayBuffer
from tadpole.learner.tdmpc import TDMPC, load_checkpoint, save_checkpoint
from tadpole.learner.validate import EpisodeCheck
from tadpole.protos import learner_pb2, learner_pb2_grpc
from tadpole.common.normalization import RewardStats

log = logging.getLogger(__name__)

SERVICE_NAME = "tadpole.v1.LearnerService"
LEARNER_WORK_CALLS = 28
"""Act and PutEpisode calls in progress at once; more are refused (RESOURCE_EXHAUSTED)."""
LEARNER_QUICK_CALLS = 4
"""Health checks and GetInfo calls in progress at once, apart from the work calls."""
CHECKPOINT = "checkpoint"
METRICS_CSV = "metrics.csv"
EVAL_CSV = "eval.csv"


@dataclass
class _ActItem:
    actor_id: str
    states: np.ndarray  # (N, obs_dim) float32
    env_ids: list[int]
    first: list[bool]
    explore: bool
    eval: bool


class InvalidAct(InvalidRequest):
    """An Act request that cannot be planned for (INVALID_ARGUMENT, through `status_for`)."""


def _decode_states(request: learner_pb2.ActRequest, obs_dim: int, max_rows: int) -> np.ndarray:
    shape = list(request.shape)
    if len(shape) != 2 or shape[1] != obs_dim:
        raise InvalidAct(f"states shape must be (N, {obs_dim}), got {shape}")
    n = shape[0]
    if not 1 <= n <= max_rows:
        raise InvalidAct(f"1..{max_rows} states per Act request, got {n}")
    if len(request.states) != n * obs_dim * 4:
        raise InvalidAct(
            f"states has {len(request.states)} bytes; shape {shape} needs {n * obs_dim * 4}"
        )
    if len(request.env_ids) != n or len(set(request.env_ids)) != n:
        raise InvalidAct(f"env_ids must be {n} distinct values, got {list(request.env_ids)}")
    if len(request.first) not in (0, n):
        raise InvalidAct(f"first must be empty or have {n} values, got {len(request.first)}")
    states = np.frombuffer(request.states, dtype="<f4").reshape(n, obs_dim).astype(np.float32)
    if not np.isfinite(states).all():
        raise InvalidAct("states contain NaN or infinity")
    return states


def _checkpoint_versions(run_dir: Path) -> list[int]:
    """The version numbers N of the RUN_DIR/checkpoint-N folders, ascending."""
    prefix = f"{CHECKPOINT}-"
    out = []
    for p in run_dir.glob(f"{prefix}*"):
        number = p.name[len(prefix) :]
        if number.isdigit() and p.is_dir():
            out.append(int(number))
    return sorted(out)


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The newest whole checkpoint of a run folder, or None.

    A version folder appears only by the atomic rename of a fully written (fsynced)
    temporary folder, so every checkpoint-N is whole; the highest N is the newest. A run
    from before versioned checkpoints has a plain RUN_DIR/checkpoint folder instead.
    """
    versions = _checkpoint_versions(run_dir)
    if versions:
        return run_dir / f"{CHECKPOINT}-{versions[-1]:06d}"
    legacy = run_dir / CHECKPOINT
    if not legacy.is_symlink() and (legacy / "learner.json").exists():
        return legacy
    return None


def _write_synced(path: Path, text: str) -> None:
    with open(path, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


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


class _Rate:
    """Env steps/s over the last minute (steps counted when the actors take them) and
    updates/s over the last 10 s."""

    def __init__(self, window_s: float = 60.0):
        self.window_s = window_s
        self.start = time.monotonic()
        self._lock = threading.Lock()  # Act's batcher thread adds, the metrics writer reads
        self._steps: list[tuple[float, int]] = []
        self._updates: list[float] = []

    def add(self, steps: int) -> None:
        with self._lock:
            self._steps.append((time.monotonic(), steps))

    def update(self) -> None:
        self._updates.append(time.monotonic())
        if len(self._updates) > 4096:
            del self._updates[:2048]

    def steps_per_s(self) -> float:
        """Steps in the window over the window's length (shorter only while the learner is
        younger than the window; never under a second)."""
        now = time.monotonic()
        with self._lock:
            self._steps = [(t, n) for t, n in self._steps if now - t < self.window_s]
            steps = sum(n for _, n in self._steps)
        return steps / max(min(self.window_s, now - self.start), 1.0)

    def updates_per_s(self) -> float:
        now = time.monotonic()
        recent = [t for t in self._updates if now - t < 10.0]
        if len(recent) < 2:
            return 0.0
        return (len(recent) - 1) / max(recent[-1] - recent[0], 1e-6)


def succeeded(success: np.ndarray, rule: str = "last") -> bool:
    """Whether an episode succeeded: its LAST step's success flag (the authors' rule,
    train_mw.py: `info['success']` of the final step), or with rule "any" any step's."""
    flags = np.asarray(success, np.bool_)
    if not flags.size:
        return False
    return bool(flags[-1]) if rule == "last" else bool(flags.any())


@dataclass
class _Round:
    number: int
    env_steps: int  # when the round was opened
    updates: int
    source: str  # "schedule" (every eval_freq env steps) or the actor id that ran it unasked
    requests_left: int = 0
    episodes: int = 0
    successes: int = 0  # by the last step's flag (the authors' rule)
    successes_any: int = 0  # by any step's flag
    gt_return: float = 0.0
    text_return: float = 0.0


class Evaluations:
    """Evaluation rounds and their success rates, one row per round in RUN_DIR/eval.csv.

    Every `eval_freq` env steps a round opens: the next `eval_episodes` training-episode acks
    ask their actor for an evaluation episode (`request_eval`), and the round closes once
    `eval_episodes` of those arrive (the paper's Meta-World protocol: 30 episodes every 20k
    env steps). Evaluation episodes from an actor nobody asked (an `--eval-only` actor, the
    runner's final evaluation) form that actor's own round of `eval_episodes`. A round still
    open at shutdown is written with the episodes it has: every row says its episode count.
    Evaluation episodes arriving after their round closed are in metrics.csv only.

    An episode is a success when its LAST step succeeded (the authors' rule): `successes` and
    `success_rate`, which the plot and the final line report. `successes_any` and
    `success_any_rate` count an episode with any successful step, for comparison.
    """

    FIELDS = ["round", "source", "env_steps", "updates", "episodes", "successes",
              "success_rate", "successes_any", "success_any_rate", "gt_return", "text_return",
              "time"]  # fmt: skip

    def __init__(self, path: Path, eval_freq: int, eval_episodes: int, env_steps: int):
        if eval_freq < 1 or eval_episodes < 1:
            raise ValueError("eval_freq and eval_episodes must be positive")
        self.path = path
        self.eval_freq, self.eval_episodes = eval_freq, eval_episodes
        self.next_at = (env_steps // eval_freq + 1) * eval_freq
        self._number = self._rows_on_disk()
        self._scheduled: list[_Round] = []  # open, oldest first
        self._asked: dict[str, _Round] = {}  # actor -> the round it was last asked for
        self._unasked: dict[str, _Round] = {}  # actor -> its own open round
        self._lock = threading.Lock()

    def _rows_on_disk(self) -> int:
        if not self.path.exists():
            return 0
        with open(self.path, newline="") as f:
            return sum(1 for _ in csv.DictReader(f))

    def _open(self, source: str, env_steps: int, updates: int) -> _Round:
        return _Round(0, env_steps, updates, source)  # numbered when written

    def after_train_episode(self, actor_id: str, env_steps: int, updates: int) -> bool:
        """Note a training episode's steps; True when its actor should run an evaluation."""
        with self._lock:
            if env_steps >= self.next_at:
                r = self._open("schedule", env_steps, updates)
                r.requests_left = self.eval_episodes
                self._scheduled.append(r)
                while self.next_at <= env_steps:
                    self.next_at += self.eval_freq
            for r in self._scheduled:
                if r.requests_left > 0:
                    r.requests_left -= 1
                    self._asked[actor_id] = r
                    return True
            return False

    def add(self, ep: Episode, env_steps: int, updates: int) -> None:
        """Count an evaluation episode into its round; write the round once it is full."""
        with self._lock:
            r = self._asked.get(ep.actor_id)
            if r is None:
                r = self._unasked.get(ep.actor_id)
                if r is None:
                    r = self._unasked[ep.actor_id] = self._open(ep.actor_id, env_steps, updates)
            elif r.episodes >= self.eval_episodes:
                return  # a late one: its round is written
            r.episodes += 1
            r.successes += int(succeeded(ep.success))
            r.successes_any += int(succeeded(ep.success, "any"))
            r.gt_return += ep.gt_return
            r.text_return += ep.text_return
            if r.episodes >= self.eval_episodes:
                self._write(r)
                if r in self._scheduled:
                    self._scheduled.remove(r)
                if self._unasked.get(ep.actor_id) is r:
                    del self._unasked[ep.actor_id]

    def _write(self, r: _Round) -> None:
        self._number += 1
        r.number = self._number
        new = not self.path.exists()
        with open(self.path, "a", newline="") as f:
            out = csv.DictWriter(f, self.FIELDS)
            if new:
                out.writeheader()
            n = max(r.episodes, 1)
            out.writerow({
                "round": r.number, "source": r.source, "env_steps": r.env_steps,
                "updates": r.updates, "episodes": r.episodes, "successes": r.successes,
                "success_rate": f"{r.successes / n:.4f}", "successes_any": r.successes_any,
                "success_any_rate": f"{r.successes_any / n:.4f}",
                "gt_return": f"{r.gt_return / n:.4f}",
                "text_return": f"{r.text_return / n:.4f}", "time": f"{time.time():.3f}",
            })  # fmt: skip

    def close(self) -> None:
        """Write the rounds still open, with the episodes they got."""
        with self._lock:
            for r in [*self._scheduled, *self._unasked.values()]:
                if r.episodes:
                    self._write(r)
            self._scheduled.clear()
            self._unasked.clear()


class _MetricsWriter:
    """One CSV row per received episode (train and eval), mirrored to TensorBoard."""

    FIELDS = [
        "time", "kind", "actor_id", "episode", "env_steps", "updates", "steps",
        "text_return", "gt_return", "success", "success_any", "env_steps_per_s", "updates_per_s",
        "consistency_loss", "reward_loss", "value_loss", "pi_loss", "total_loss",
    ]  # fmt: skip

    def __init__(self, run_dir: Path, tensorboard: bool):
        path = run_dir / METRICS_CSV
        new = not path.exists()
        self._file = open(path, "a", newline="")  # noqa: SIM115
        self._csv = csv.DictWriter(self._file, self.FIELDS, extrasaction="ignore")
        if new:
            self._csv.writeheader()
        self._lock = threading.Lock()
        self._tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(str(run_dir / "tensorboard"))
            except ImportError:  # tensorboard is optional
                log.warning("tensorboard is not installed; metrics go to %s only", path)

    def episode(self, learner: Learner, ep: Episode) -> None:
        status = learner.status()
        row = {
            "time": f"{time.time():.3f}",
            "kind": "eval" if ep.eval else "train",
            "actor_id": ep.actor_id,
            "episode": ep.episode,
            "steps": ep.steps,
            "text_return": ep.text_return,
            "gt_return": ep.gt_return,
            "success": float(succeeded(ep.success)),
            "success_any": float(succeeded(ep.success, "any")),
            **status,
        }
        with self._lock:
            self._csv.writerow(row)
            self._file.flush()
            if self._tb is not None:
                kind = row["kind"]
                step = int(status["env_steps"])
                for key in ("text_return", "gt_return", "success"):
                    self._tb.add_scalar(f"{kind}/{key}", float(row[key]), step)
                for key, value in status.items():
                    if key not in ("env_steps", "episodes"):
                        self._tb.add_scalar(f"train/{key}", float(value), step)

    def close(self) -> None:
        with self._lock:
            self._file.close()
            if self._tb is not None:
                self._tb.close()


class LearnerServicer(learner_pb2_grpc.LearnerServiceServicer):
    """gRPC face of a Learner: validation and status codes here, the work in Learner."""

    def __init__(self, learner: Learner, config: LearnConfig):
        self.learner = learner
        self.config = config
        self.batcher: DynamicBatcher[_ActItem, tuple[np.ndarray, bool]] = DynamicBatcher(
            learner.act_batch,
            max_batch=config.max_act_batch,
            max_delay_s=config.act_delay_ms / 1000.0,
            max_queue=1024,
            name="tadpole-act",
        )

    def Act(self, request: learner_pb2.ActRequest, context: grpc.ServicerContext):
        try:
            states = _decode_states(request, self.learner.obs_dim, self.config.max_act_batch)
            if not request.actor_id:
                raise InvalidAct("actor_id is required")
        except InvalidAct as e:
            abort(context, e)
        item = _ActItem(
            request.actor_id,
            states,
            list(request.env_ids),
            list(request.first),
            request.explore,
            request.eval,
        )
        deadline = deadline_of(context)
        try:
            pending = self.batcher.submit(item, states.shape[0], deadline)
            actions, random = pending.result(timeout=time_left(deadline))
        except Exception as e:  # full, closed, deadline passed, the planner failed: one table
            abort(context, e, "planning")
        return learner_pb2.ActResponse(
            actions=np.ascontiguousarray(actions, dtype="<f4").tobytes(),
            shape=list(actions.shape),
            random=random,
            weights_version=self.learner.weights_version,
        )

    def PutEpisode(self, request: learner_pb2.Episode, context: grpc.ServicerContext):
        try:
            ep = decode_episode(request.payload)
            if (ep.actor_id, ep.episode) != (request.actor_id, request.episode):
                raise EpisodeError(
                    f"payload names ({ep.actor_id}, {ep.episode}), the request "
                    f"({request.actor_id}, {request.episode})"
                )
            duplicate, request_eval = self.learner.put_episode(ep)
        except EpisodeError as e:
            abort(context, InvalidRequest(f"bad episode: {e}"))
        except OSError as e:  # the log could not be written (a full disk): rolled back, retry
            abort(context, NotReady(f"the episode log could not be written ({e.strerror or e})"))
        return learner_pb2.EpisodeAck(
            actor_id=request.actor_id,
            episode=request.episode,
            duplicate=duplicate,
            env_steps=self.learner.env_steps,
            request_eval=request_eval,
        )

    def GetInfo(self, request: learner_pb2.LearnerInfoRequest, context: grpc.ServicerContext):
        lr = self.learner
        return learner_pb2.LearnerInfo(
            version=tadpole.__version__,
            task=self.config.task,
            prompt=lr.prompt,
            obs_dim=lr.obs_dim,
            action_dim=lr.action_dim,
            env_steps=lr.env_steps,
            seed_steps=lr.cfg.seed_steps,
            episode_steps=lr.episode_steps,
            max_act_batch=self.config.max_act_batch,
            max_message_bytes=int(self.config.max_message_mb * 2**20),
            acted_steps=max(lr.acted_steps, lr.env_steps),
            updates=lr.updates,
            updates_target=lr.updates + max(lr.updates_due(), 0),
            trained=lr.trained,
        )


class LearnerServer:
    """The learner, its gRPC server (with health) and its training thread."""

    def __init__(self, config: LearnConfig):
        self.config = config
        # the one server builder (bind policy first: nothing is loaded for a refused address)
        self.server = GrpcServer(
            host=config.host,
            port=config.port,
            guarded=(SERVICE_NAME,),
            work=Slots("learner calls", LEARNER_WORK_CALLS),
            quick=LEARNER_QUICK_CALLS,
            token=config.token,
            allow_open=config.insecure_no_token,
            tls_cert=config.tls_cert,
            tls_key=config.tls_key,
            max_message_bytes=int(config.max_message_mb * 2**20),
            quick_methods=(f"/{SERVICE_NAME}/GetInfo",),
            thread_prefix="tadpole-learn",
        )
        self.grpc, self.health = self.server.grpc, self.server.health
        self.learner = Learner(config)
        self.servicer = LearnerServicer(self.learner, config)
        learner_pb2_grpc.add_LearnerServiceServicer_to_server(self.servicer, self.grpc)
        self.server.enable_reflection()
        self._stop = threading.Event()
        self.failed = threading.Event()
        """Set when the training thread died: health is NOT_SERVING and `run` exits with 1."""
        self.failure: BaseException | None = None
        self._trainer = threading.Thread(target=self._train, name="tadpole-train", daemon=True)
        self.port = 0

    def start(self) -> int:
        self.port = self.server.start()
        self.server.set_health(True)
        self._trainer.start()
        return self.port

    def _train(self) -> None:
        try:
            while not self._stop.is_set():
                if self.learner.updates_due() > 0:
                    self.learner.train_step()
                else:
                    self.learner.wait_for_data(0.2)
                self.learner.maybe_checkpoint()
        except Exception as e:
            # A learner that no longer learns must say so and go: health turns NOT_SERVING
            # and `run` exits non-zero, so the supervisor (compose, Ray, the runner) restarts
            # it from its checkpoint and episode log.
            log.exception("the training thread failed; the learner stops")
            self.failure = e
            self.server.set_health(False)
            self.failed.set()

    def stop(self, grace: float = 2.0) -> bool:
        """Stop serving (bounded: `GrpcServer.stop`), finish the current update, write a final
        checkpoint. False if grpcio did not confirm its stop (leave with os._exit then)."""
        # past the grace, fail the plans Act calls still wait on, so their handlers return
        clean = self.server.stop(grace, after_grace=lambda: self.servicer.batcher.close(0.0))
        self.servicer.batcher.close()
        self._stop.set()
        self.learner.wake()
        self._trainer.join(60)
        if not self.failed.is_set():  # after a failed update the agent may be half-updated
            self.learner.checkpoint()
        self.learner.close()
        return clean


def run(config: LearnConfig, stop: threading.Event | None = None) -> int:
    server = LearnerServer(config)
    port = server.start()
    if config.port_file:
        tmp = Path(f"{config.port_file}.tmp")
        tmp.write_text(f"{port}\n")
        tmp.replace(config.port_file)
    lr = server.learner
    print(
        f"tadpole learn: {config.task} on {config.host}:{port} ({lr.obs_dim}-d states, "
        f"{lr.action_dim}-d actions, {lr.episode_steps} steps/episode); run folder "
        f"{config.run_dir}; {lr.log_records} episodes and {lr.env_steps} env steps on record; "
        f"torch threads {lr.threads[0]} intra-op, {lr.threads[1]} inter-op ({lr.threads[2]})",
        flush=True,
    )
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    last = 0.0
    while not stop.wait(1.0) and not server.failed.is_set():
        if config.exit_when_trained and lr.trained:
            break
        if time.monotonic() - last > 10:
            last = time.monotonic()
            s = lr.status()
            print(
                f"tadpole learn: {s['env_steps']:.0f} env steps, {s['episodes']:.0f} episodes, "
                f"{s['updates']:.0f} updates ({s['updates_per_s']:.1f}/s)",
                flush=True,
            )
    if server.failed.is_set():
        print(
            f"tadpole learn: the training thread failed ({server.failure!r}); exiting with "
            f"code 1 (restart me: I resume from the last checkpoint and the episode log)",
            file=sys.stderr,
            flush=True,
        )
        server.stop()
        return 1
    print("tadpole learn: shutting down (final checkpoint)", flush=True)
    server.stop()
    if config.exit_when_trained and not stop.is_set():
        _final_plot(Path(config.run_dir))
    return 0


def _final_plot(run_dir: Path) -> None:
    from tadpole.common.plot import plot

    out = plot(run_dir)
    print(f"tadpole learn: step budget done; plot {out}", flush=True)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper())
    config = from_args(LearnConfig, args)
    if config.token is None and os.environ.get(TOKEN_ENV):  # read once, here at the entry point
        config = dataclasses.replace(config, token=os.environ[TOKEN_ENV])
    if allow_open_from_env():
        config = dataclasses.replace(config, insecure_no_token=True)
    try:
        if config.token is not None:
            validate_token(config.token)
        read_tls_files(config.tls_cert, config.tls_key)
        check_bind(config.host, config.token, config.insecure_no_token, "drive the learner")
    except ValueError as e:
        print(f"tadpole learn: {e}", file=sys.stderr)
        return 2
    exit_now(run(config))  # stopped in order (checkpoint written): skip the slow teardown
    return 0  # not reached


if __name__ == "__main__":
    raise SystemExit(main())
