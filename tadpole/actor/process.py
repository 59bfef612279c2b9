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
appended to `--output` (a msgpack file, `read_episodes` reads it back).

    python -m tadpole.actor.process --env cartpole-swingup --render-size 64 \
        --render-quality fast --reward-server 127.0.0.1:50051 --learner none --max-steps 50
"""

from __future__ import annotations

import argparse
import hashlib
import logging
import math
import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Protocol, TypeVar

import grpc
import msgpack
import numpy as np

from tadpole.actor.config import ActorConfig
from tadpole.config import add_arguments, from_args
from tadpole.episodes import (
    MAX_EPISODE_BYTES,
    Episode,
    EpisodeError,
    decode_episode,
    encode_episode,
)
from tadpole.protos import learner_pb2, learner_pb2_grpc

T = TypeVar("T")

#: Status codes worth retrying: the peer is down, restarting, overloaded or slow.
RETRYABLE = frozenset(
    {
        grpc.StatusCode.UNAVAILABLE,
        grpc.StatusCode.DEADLINE_EXCEEDED,
        grpc.StatusCode.RESOURCE_EXHAUSTED,
        grpc.StatusCode.ABORTED,
        grpc.StatusCode.CANCELLED,
        grpc.StatusCode.UNKNOWN,
        grpc.StatusCode.INTERNAL,
    }
)

_MAX_MESSAGE_BYTES = 64 * 2**20
_POLL_S = 0.1  # how often a blocked wait looks at the stop flag


class Stopped(Exception):
    """The actor was asked to stop while waiting; whatever was in flight is abandoned."""


class ActorError(RuntimeError):
    """A failure retrying cannot fix (bad settings, a peer that refuses our requests)."""


def _say(message: str, *, err: bool = False) -> None:
    """One line for the person running the actor (progress on stdout, problems on stderr)."""
    print(f"tadpole actor: {message}", file=sys.stderr if err else sys.stdout, flush=True)


# --- seeds ------------------------------------------------------------------------------------


def _hash_seed(*parts: object, bits: int) -> int:
    """A stable `bits`-bit integer from `parts` (the same in every process and platform)."""
    digest = hashlib.blake2b("/".join(map(str, parts)).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") >> (64 - bits)


def reward_seed(seed: int, actor_id: str, episode: int, step: int, view: int) -> int:
    """The reward server's noise seed for one frame: fixed by its place in the actor's data."""
    return _hash_seed("reward", seed, actor_id, episode, step, view, bits=63)


def env_seed(seed: int, actor_id: str, env_index: int) -> int:
    """The seed env `env_index` of this actor is built and first reset with."""
    return _hash_seed("env", seed, actor_id, env_index, bits=31)


# --- retries ----------------------------------------------------------------------------------


class Backoff:
    """Capped exponential backoff with jitter: waits of up to initial * 2^n, at most `maximum`."""

    def __init__(self, initial_s: float, maximum_s: float, rng: random.Random) -> None:
        self.initial_s = initial_s
        self.maximum_s = maximum_s
        self._rng = rng
        self.failures = 0

    def wait(self, stop: threading.Event) -> None:
        """Sleeps the next backoff interval ("equal jitter": half fixed, half random)."""
        cap = min(self.maximum_s, self.initial_s * 2.0 ** min(self.failures, 30))
        self.failures += 1
        if stop.wait(cap / 2 + self._rng.uniform(0, cap / 2)):
            raise Stopped


def _wait_future(future: Future[T] | grpc.Future, stop: threading.Event) -> T:
    """The future's result; Stopped (after cancelling it) if `stop` is set first."""
    done = threading.Event()
    future.add_done_callback(lambda _: done.set())
    while not done.wait(_POLL_S):
        if stop.is_set():
            future.cancel()
            raise Stopped
    return future.result()


def _describe(error: grpc.RpcError) -> str:
    """'CODE: details' of a failed call, on one line."""
    code = error.code()
    details = " ".join(str(error.details() or "").split())
    return f"{code.name if code else 'UNKNOWN'}: {details}"


class _Retrier:
    """Runs one kind of call until it succeeds, retrying RETRYABLE failures with backoff.

    Says once when a peer becomes unreachable and once when it is back, not on every attempt.
    """

    def __init__(self, peer: str, config: ActorConfig, rng: random.Random) -> None:
        self.peer = peer
        self._config = config
        self._rng = rng
        self.failures = 0  # failed attempts, over the actor's life
        self.last_error = ""

    def call(
        self,
        what: str,
        attempt: Callable[[], T],
        stop: threading.Event,
        on_failure: Callable[[], None] | None = None,
    ) -> T:
        """attempt() until it returns; ActorError for a non-retryable status; Stopped on stop."""
        backoff = Backoff(self._config.backoff_initial_s, self._config.backoff_max_s, self._rng)
        failing_since = 0.0
        while True:
            if stop.is_set():
                raise Stopped
            started = time.monotonic()
            try:
                result = attempt()
            except grpc.RpcError as e:
                if e.code() not in RETRYABLE:
                    raise ActorError(f"{what} on {self.peer} failed: {_describe(e)}") from None
                self.failures += 1
                self.last_error = f"{what}: {_describe(e)}"
                if backoff.failures == 0:
                    failing_since = started
                    _say(f"{self.peer}: {self.last_error}; retrying with backoff", err=True)
                if on_failure is not None:
                    on_failure()
                backoff.wait(stop)
                continue
            if backoff.failures:
                waited = time.monotonic() - failing_since
                _say(
                    f"{self.peer}: {what} works again after {backoff.failures} failed tries "
                    f"({waited:.1f} s)",
                    err=True,
                )
            return result


# --- the reward server --------------------------------------------------------------------------


class RewardScorer:
    """The reward server, through `tadpole.client.RewardClient`, with the actor's retries.

    Requests run on one worker thread, in order, so the actor can step its envs while the
    server scores the previous step (`submit`). After a failure the client is rebuilt: a fresh
    channel connects at once, so the actor's own capped backoff (not gRPC's reconnect backoff,
    which grows to minutes) sets the pace.
    """

    def __init__(self, config: ActorConfig, rng: random.Random) -> None:
        self._config = config
        self._addresses = [a.strip() for a in config.reward_server.split(",") if a.strip()]
        self._retrier = _Retrier(f"reward server {config.reward_server}", config, rng)
        self._lock = threading.Lock()  # guards the client swap against close()
        self._closed = False
        self._client = self._connect()
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="tadpole-score")

    @property
    def failures(self) -> int:
        """Failed reward requests so far (each was retried)."""
        return self._retrier.failures

    def _connect(self) -> Any:
        """A new RewardClient for the configured addresses."""
        from tadpole.client import RewardClient

        kwargs: dict[str, Any] = {"timeout_s": self._config.reward_timeout_s}
        if self._config.reward_token is not None:
            kwargs["token"] = self._config.reward_token
        try:
            return RewardClient(self._addresses, **kwargs)
        except TypeError as e:
            raise ActorError(f"this tadpole.client cannot take a reward token: {e}") from None
        except ValueError as e:  # a malformed address list or token
            raise ActorError(f"reward server {self._config.reward_server}: {e}") from None

    def _reconnect(self) -> None:
        """Drops the channel (cancelling anything on it) and opens a fresh one."""
        with self._lock:
            if not self._closed:
                self._client.close()
                self._client = self._connect()

    def submit(
        self, frames: np.ndarray, prompt: str, seeds: Sequence[int], stop: threading.Event
    ) -> Future[np.ndarray]:
        """Scores (N, H, W, 3) frames in the background: a future of (N,) float32 rewards.

        A failed request is retried with the same seeds until it succeeds or `stop` is set.
        """
        return self._pool.submit(self._score, frames, prompt, [int(s) for s in seeds], stop)

    def score(
        self, frames: np.ndarray, prompt: str, seeds: Sequence[int], stop: threading.Event
    ) -> np.ndarray:
        """`submit` and wait: (N,) float32 rewards."""
        return _wait_future(self.submit(frames, prompt, seeds, stop), stop)

    def _score(
        self, frames: np.ndarray, prompt: str, seeds: list[int], stop: threading.Event
    ) -> np.ndarray:
        """One Score request, retried; checks that the answer fits the request."""

        def attempt() -> np.ndarray:
            result = self._client.score(frames, prompt, seeds)
            rewards = np.asarray(result.rewards, dtype=np.float32)
            if rewards.shape != (len(frames),) or [int(s) for s in result.seeds] != seeds:
                raise ActorError(
                    f"reward server answered {rewards.shape[0]} rewards (or other seeds) "
                    f"for {len(frames)} frames"
                )
            if not np.isfinite(rewards).all():
                raise ActorError(f"reward server returned non-finite rewards: {rewards}")
            return rewards

        return self._retrier.call("Score", attempt, stop, on_failure=self._reconnect)

    def close(self) -> None:
        """Closes the channel (cancelling a request in flight) and the worker thread."""
        with self._lock:
            self._closed = True
            self._client.close()
        self._pool.shutdown(wait=False, cancel_futures=True)


# --- actions: the learner, or a local random policy ------------------------------------------


@dataclass(frozen=True)
class Actions:
    """One Act answer: (N, action_dim) float32 actions in [-1, 1]."""

    actions: np.ndarray
    random: bool  # uniform random seed-phase actions, not plans
    weights_version: int


class Policy(Protocol):
    """Where actions come from: the learner over gRPC, or uniform random here."""

    def act(
        self,
        states: np.ndarray,
        env_ids: Sequence[int],
        first: Sequence[bool],
        *,
        explore: bool,
        eval: bool,
        stop: threading.Event,
    ) -> Actions:
        """Actions for (N, obs_dim) float32 states, one row per env in `env_ids`."""
        ...


class RandomPolicy:
    """`--learner none`: uniform random actions in [-1, 1] (eval episodes too: no policy)."""

    def __init__(self, action_dim: int, seed: int) -> None:
        self.action_dim = action_dim
        self._rng = np.random.default_rng(seed)

    def act(
        self,
        states: np.ndarray,
        env_ids: Sequence[int],
        first: Sequence[bool],
        *,
        explore: bool,
        eval: bool,
        stop: threading.Event,
    ) -> Actions:
        """Uniform random actions, one row per state."""
        shape = (states.shape[0], self.action_dim)
        return Actions(self._rng.uniform(-1.0, 1.0, shape).astype(np.float32), True, 0)


class LearnerLink:
    """The learner's `tadpole.v1.LearnerService`: Act, PutEpisode and GetInfo with retries.

    Calls do not wait for a connection (they fail fast while the learner is down, and the
    retry loop backs off); gRPC's own reconnect backoff is capped at `backoff_max_s`.
    """

    def __init__(self, config: ActorConfig, action_dim: int, rng: random.Random) -> None:
        self._config = config
        self.action_dim = action_dim
        self.address = config.learner
        max_backoff_ms = int(config.backoff_max_s * 1000)
        self._channel = grpc.insecure_channel(
            config.learner,
            options=[
                ("grpc.max_send_message_length", _MAX_MESSAGE_BYTES),
                ("grpc.max_receive_message_length", _MAX_MESSAGE_BYTES),
                ("grpc.initial_reconnect_backoff_ms", min(1000, max_backoff_ms)),
                ("grpc.min_reconnect_backoff_ms", min(1000, max_backoff_ms)),
                ("grpc.max_reconnect_backoff_ms", max_backoff_ms),
            ],
        )
        self._stub = learner_pb2_grpc.LearnerServiceStub(self._channel)
        self.act_retries = _Retrier(f"learner {config.learner}", config, rng)
        self.put_retries = _Retrier(f"learner {config.learner}", config, rng)

    def _unary(self, method: Any, request: Any, stop: threading.Event) -> Any:
        """One call with the learner deadline that gives up when `stop` is set."""
        future = method.future(request, timeout=self._config.learner_timeout_s)
        return _wait_future(future, stop)

    def info(self, stop: threading.Event) -> learner_pb2.LearnerInfo:
        """The learner's task, sizes and limits (waits for the learner to come up)."""
        request = learner_pb2.LearnerInfoRequest()
        return self.act_retries.call(
            "GetInfo", lambda: self._unary(self._stub.GetInfo, request, stop), stop
        )

    def act(
        self,
        states: np.ndarray,
        env_ids: Sequence[int],
        first: Sequence[bool],
        *,
        explore: bool,
        eval: bool,
        stop: threading.Event,
    ) -> Actions:
        """Asks the learner for one action per state (one request for all of them)."""
        request = learner_pb2.ActRequest(
            actor_id=self._config.actor_id,
            states=np.ascontiguousarray(states, dtype="<f4").tobytes(),
            shape=list(states.shape),
            env_ids=[int(i) for i in env_ids],
            first=[bool(f) for f in first],
            explore=explore,
            eval=eval,
        )
        response = self.act_retries.call(
            "Act", lambda: self._unary(self._stub.Act, request, stop), stop
        )
        return self._actions(response, states.shape[0])

    def _actions(self, response: learner_pb2.ActResponse, n: int) -> Actions:
        """Checks an ActResponse against what was asked; ActorError if it does not fit."""
        want = (n, self.action_dim)
        if tuple(response.shape) != want or len(response.actions) != n * self.action_dim * 4:
            raise ActorError(
                f"learner answered actions of shape {list(response.shape)} "
                f"({len(response.actions)} bytes) for {want}"
            )
        actions = np.frombuffer(response.actions, dtype="<f4").astype(np.float32).reshape(want)
        if not np.isfinite(actions).all():
            raise ActorError("learner answered non-finite actions")
        return Actions(actions, bool(response.random), int(response.weights_version))

    def put(
        self, episode: Episode, payload: bytes, stop: threading.Event
    ) -> learner_pb2.EpisodeAck:
        """Uploads one episode until the learner acknowledges it (a resend is harmless)."""
        request = learner_pb2.Episode(
            actor_id=episode.actor_id, episode=episode.episode, payload=payload
        )

        attempts = 0

        def attempt() -> learner_pb2.EpisodeAck:
            nonlocal attempts
            attempts += 1
            ack = self._unary(self._stub.PutEpisode, request, stop)
            if ack.actor_id != episode.actor_id or ack.episode != episode.episode:
                raise ActorError(
                    f"learner acknowledged ({ack.actor_id!r}, {ack.episode}) for "
                    f"({episode.actor_id!r}, {episode.episode})"
                )
            if ack.duplicate and attempts == 1:  # not our resend: an earlier actor's episode
                raise ActorError(
                    f"the learner already has episode {episode.episode} of "
                    f"{episode.actor_id!r} from before this actor started; a restarted actor "
                    "needs a new --actor-id or a --first-episode past its last episode"
                )
            return ack

        return self.put_retries.call("PutEpisode", attempt, stop)

    def close(self) -> None:
        """Closes the channel."""
        self._channel.close()


# --- where episodes go ------------------------------------------------------------------------


@dataclass
class ActorStats:
    """Counters, read by the progress line and by tests."""

    env_steps: int = 0  # agent steps, summed over envs
    episodes: int = 0  # complete episodes handed to the outbox / file
    delivered: int = 0  # acknowledged by the learner (or written to the file)
    duplicates: int = 0  # of those, acks that said the learner already had it
    eval_episodes: int = 0
    random_steps: int = 0  # env steps whose actions were seed-phase random
    rounds: int = 0
    dropped_rounds: int = 0  # rounds abandoned at shutdown (never sent)
    paused: bool = False  # waiting for acknowledgements before the next round
    pause_reason: str = ""
    paused_s: float = 0.0
    text_reward_sum: float = 0.0  # over all steps, for the mean on progress lines
    last_gt_return: float = math.nan  # mean over the last round's episodes
    last_eval_video: str = ""
    learner_env_steps: int = 0  # from the last EpisodeAck


class Outbox:
    """Complete episodes waiting for the learner's acknowledgement, sent in order by a thread.

    An episode leaves only when its EpisodeAck arrives, so a learner restart costs a resend,
    never an episode. `request_eval` on an ack is remembered for the next round.
    """

    def __init__(self, link: LearnerLink, stats: ActorStats, capacity: int) -> None:
        self.link = link
        self._stats = stats
        self.capacity = capacity
        self._pending: deque[tuple[Episode, bytes]] = deque()
        self._cond = threading.Condition()
        self._stop = threading.Event()  # set once the flush is over
        self.eval_requested = threading.Event()
        self.failure: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="tadpole-outbox", daemon=True)
        self._thread.start()

    def __len__(self) -> int:
        """Episodes not yet acknowledged (the one being sent included)."""
        with self._cond:
            return len(self._pending)

    def put(self, episode: Episode) -> None:
        """Queues a complete episode for sending."""
        payload = encode_episode(episode)
        with self._cond:
            self._pending.append((episode, payload))
            self._cond.notify_all()

    def has_room(self, n: int) -> bool:
        """True when n more episodes fit in the backlog."""
        with self._cond:
            return len(self._pending) + n <= self.capacity

    def wait(self, timeout: float) -> None:
        """Sleeps until an acknowledgement arrives (or `timeout`)."""
        with self._cond:
            self._cond.wait(timeout)

    def check(self) -> None:
        """Raises the sender's fatal error, if it had one."""
        if self.failure is not None:
            raise ActorError(str(self.failure))

    def _run(self) -> None:
        """Sends the oldest pending episode until acknowledged, then the next."""
        while True:
            with self._cond:
                while not self._pending and not self._stop.is_set():
                    self._cond.wait()
                if self._stop.is_set():
                    return
                episode, payload = self._pending[0]
            try:
                ack = self.link.put(episode, payload, self._stop)
            except Stopped:
                return
            except BaseException as e:  # fatal: the actor stops (see check())
                self.failure = e
                with self._cond:
                    self._cond.notify_all()
                return
            with self._cond:
                self._pending.popleft()
                self._stats.delivered += 1
                self._stats.duplicates += int(ack.duplicate)
                self._stats.learner_env_steps = int(ack.env_steps)
                if ack.request_eval:
                    self.eval_requested.set()
                self._cond.notify_all()

    def flush(self, timeout_s: float) -> int:
        """Waits up to `timeout_s` for every episode to be acknowledged; returns how many were
        not. The sender stops either way."""
        until = time.monotonic() + timeout_s
        with self._cond:
            while self._pending and self.failure is None:
                left = until - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(min(left, _POLL_S))
            remaining = len(self._pending)
            self._stop.set()
            self._cond.notify_all()
        self._thread.join(timeout=5.0)
        return remaining


class EpisodeFile:
    """`--learner none --output FILE`: episodes appended to a local file, each as soon as it is
    complete. The file is a msgpack stream of bin objects, each one `encode_episode` document."""

    def __init__(self, path: str | Path | None, stats: ActorStats) -> None:
        self.path = None if path is None else Path(path)
        self._stats = stats
        self._file: BinaryIO | None = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "ab")  # noqa: SIM115 (closed in close())
        self.eval_requested = threading.Event()  # never set: there is no learner to ask

    def __len__(self) -> int:
        return 0

    def put(self, episode: Episode) -> None:
        """Appends one episode (flushed to the OS at once, whole or not at all on the reader's
        side: a torn tail is detected by read_episodes)."""
        if self._file is not None:
            self._file.write(msgpack.packb(encode_episode(episode), use_bin_type=True))
            self._file.flush()
        self._stats.delivered += 1

    def has_room(self, n: int) -> bool:
        return True

    def wait(self, timeout: float) -> None:
        time.sleep(timeout)

    def check(self) -> None:
        return None

    def flush(self, timeout_s: float) -> int:
        """Closes the file; nothing is ever left unwritten."""
        if self._file is not None:
            self._file.close()
            self._file = None
        return 0


def read_episodes(path: str | Path) -> Iterator[Episode]:
    """The episodes of an `--output` file, in order; EpisodeError names a damaged record."""
    with open(path, "rb") as f:
        unpacker = msgpack.Unpacker(
            f, max_bin_len=MAX_EPISODE_BYTES, max_str_len=0, max_array_len=0, max_map_len=0
        )
        index = 0
        while True:
            try:
                record = unpacker.unpack()
            except msgpack.OutOfData:
                if unpacker.tell() != os.fstat(f.fileno()).st_size:
                    raise EpisodeError(
                        f"{path}: record {index} is cut short (a torn write?)"
                    ) from None
                return
            except Exception as e:  # a torn or foreign record
                raise EpisodeError(f"{path}: record {index}: {type(e).__name__}: {e}") from None
            if not isinstance(record, bytes):
                raise EpisodeError(f"{path}: record {index} is not an episode document")
            yield decode_episode(record)
            index += 1


# --- the actor ----------------------------------------------------------------------------------


@dataclass
class _Trace:
    """One env's episode so far."""

    episode: int
    obs: list[np.ndarray]
    action: list[np.ndarray] = field(default_factory=list)
    text_reward: list[float] = field(default_factory=list)
    reward: list[float] = field(default_factory=list)
    gt_reward: list[float] = field(default_factory=list)
    success: list[bool] = field(default_factory=list)
    view_rewards: list[np.ndarray] = field(default_factory=list)
    random_steps: int = 0
    weights_version: int = 0
    done: bool = False


@dataclass(frozen=True)
class _Step:
    """One lockstep step whose rewards may still be on their way."""

    active: list[int]  # the envs that stepped
    actions: Actions
    infos: list[dict[str, Any]]
    rewards: Future[np.ndarray]  # (A * V,) float32


class Actor:
    """One actor process's work; `run()` once (it owns its envs and connections for that long)."""

    def __init__(self, config: ActorConfig) -> None:
        """Builds the K envs (ValueError for an unknown task, camera or size)."""
        from tadpole.actor.envs import make_env

        self.config = config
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
                    )
                )
        except Exception:
            self._close_envs()
            raise
        env = self.envs[0]
        self.obs_dim = int(env.observation_space.shape[0])
        self.action_dim = int(env.action_space.shape[0])
        self.views = len(env.cameras)
        self.episode_steps = min(env.max_episode_steps, config.max_steps or env.max_episode_steps)
        self.prompt = config.prompt or env.default_prompt
        self.next_episode = config.first_episode
        self._reset_seeds: list[int | None] = [
            env_seed(config.seed, config.actor_id, i) for i in range(len(self.envs))
        ]
        self._done = threading.Event()
        self.scorer: RewardScorer | None = None  # while running
        self.link: LearnerLink | None = None  # while running, unless --learner none
        self._sink: Outbox | EpisodeFile | None = None
        self._flushed = False

    # --- setup ---

    def _connect(self, stop: threading.Event) -> tuple[Policy, Outbox | EpisodeFile]:
        """The action source and the episode sink this config asks for."""
        if self.config.local:
            policy = RandomPolicy(
                self.action_dim, env_seed(self.config.seed, self.config.actor_id, -2)
            )
            where = self.config.output or "nowhere (no --output)"
            _say(f"no learner: uniform random actions; episodes go to {where}")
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
            _say(f"prompt {c.prompt!r} differs from {where}'s {info.prompt!r}", err=True)

    # --- the loop ---

    def run(self, stop: threading.Event | None = None) -> int:
        """Runs until `episodes` are done or `stop` is set; 0, or 1 after a fatal error."""
        stop = stop or threading.Event()
        c = self.config
        scorer: RewardScorer | None = None
        sink: Outbox | EpisodeFile | None = None
        reporter = threading.Thread(target=self._report, name="tadpole-progress", daemon=True)
        try:
            scorer = self.scorer = RewardScorer(c, self._rng)
            policy, sink = self._connect(stop)
            _say(
                f"{c.actor_id}: {c.num_envs} x {c.env}, prompt {self.prompt!r}, "
                f"{self.episode_steps} steps per episode, {self.views} view(s), reward server "
                f"{c.reward_server}, learner {c.learner}"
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
                    self.stats.dropped_rounds += 1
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
            _say(f"error: {e}", err=True)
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
        _say(f"paused: {self.stats.pause_reason}", err=True)
        try:
            while not sink.has_room(n):
                sink.check()
                if stop.is_set():
                    raise Stopped
                sink.wait(_POLL_S)
        finally:
            self.stats.paused = False
            self.stats.paused_s += time.monotonic() - started
        _say(f"resumed after {time.monotonic() - started:.1f} s paused", err=True)

    def _reset(self, i: int) -> np.ndarray:
        """Starts env i's next episode (its first reset uses the env's seed)."""
        seed, self._reset_seeds[i] = self._reset_seeds[i], None
        obs, _ = self.envs[i].reset(seed=seed)
        return obs

    def _round(
        self,
        n: int,
        evaluate: bool,
        policy: Policy,
        scorer: RewardScorer,
        sink: Outbox | EpisodeFile,
        stop: threading.Event,
    ) -> tuple[list[_Trace], list[np.ndarray]]:
        """Runs one episode in each of the first n envs, in lockstep; Stopped drops it whole."""
        traces = [_Trace(self.next_episode + i, [self._reset(i)]) for i in range(n)]
        self.next_episode += n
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
            batch = np.concatenate(views)  # (A * V, H, W, 3)
            seeds = [
                reward_seed(self.config.seed, self.config.actor_id, traces[i].episode, step, v)
                for i in active
                for v in range(self.views)
            ]
            scored = scorer.submit(batch, self.prompt, seeds, stop)
            if pending is not None:  # the previous step was scored while these envs stepped
                self._settle(pending, traces, stop)
            pending = _Step(active, out, infos, scored)
            if video and active[0] == 0:  # env 0's first camera, for the eval video
                frames.append(views[0][0])
            self.stats.env_steps += len(active)
            self.stats.random_steps += len(active) * int(out.random)
        if pending is not None:
            self._settle(pending, traces, stop)
        return traces, frames

    def _settle(self, step: _Step, traces: list[_Trace], stop: threading.Event) -> None:
        """Waits for a step's rewards, then appends its transitions to the envs' episodes."""
        rewards: np.ndarray = _wait_future(step.rewards, stop)
        rewards = rewards.reshape(len(step.active), self.views)  # (A, V)
        for row, i in enumerate(step.active):
            self._record(traces[i], step.actions, row, rewards[row], step.infos[row])

    def _record(
        self, trace: _Trace, out: Actions, row: int, view_rewards: np.ndarray, info: dict
    ) -> None:
        """Appends one transition to an env's episode."""
        from tadpole.actor.envs import step_reward

        text = float(view_rewards.mean())
        success = bool(info.get("success", 0.0))
        trace.action.append(out.actions[row])
        trace.view_rewards.append(view_rewards)
        trace.text_reward.append(text)
        trace.reward.append(step_reward(text, success, self.envs[0].success_bonus))
        trace.gt_reward.append(float(info["gt_reward"]))
        trace.success.append(success)
        trace.random_steps += int(out.random)
        trace.weights_version = out.weights_version
        self.stats.text_reward_sum += text

    def _episode(self, env_index: int, trace: _Trace, evaluate: bool) -> Episode:
        """A finished trace as an Episode."""
        f32 = np.float32
        return Episode(
            actor_id=self.config.actor_id,
            episode=trace.episode,
            task=self.config.env,
            prompt=self.prompt,
            obs=np.stack(trace.obs).astype(f32),
            action=np.stack(trace.action).astype(f32),
            reward=np.asarray(trace.reward, f32),
            text_reward=np.asarray(trace.text_reward, f32),
            gt_reward=np.asarray(trace.gt_reward, f32),
            success=np.asarray(trace.success, np.bool_),
            view_rewards=np.stack(trace.view_rewards).astype(f32),
            eval=evaluate,
            seed=env_seed(self.config.seed, self.config.actor_id, env_index),
            env_index=env_index,
            extra={
                "random_steps": float(trace.random_steps),
                "weights_version": float(trace.weights_version),
            },
        )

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
        success = sum(bool(ep.success.any()) for ep in episodes)
        text = float(np.mean([ep.text_return for ep in episodes]))
        where = ""
        if frames and self.config.eval_dir:
            from tadpole.actor.video import write_mp4

            name = f"{self.config.actor_id}-episode{episodes[0].episode:06d}.mp4"
            fps = self.config.video_fps or int(self.envs[0].metadata.get("render_fps", 30))
            try:
                path = write_mp4(Path(self.config.eval_dir) / name, np.stack(frames), fps)
            except (OSError, RuntimeError, subprocess.TimeoutExpired) as e:
                _say(f"could not write the eval video {name}: {e}", err=True)
            else:
                self.stats.last_eval_video = str(path)
                where = f"; video {path}"
        first, last = episodes[0].episode, episodes[-1].episode
        which = f"episode {first}" if first == last else f"episodes {first}-{last}"
        spread = f" (min {min(gt):.2f}, max {max(gt):.2f})" if len(gt) > 1 else ""
        _say(
            f"eval {which}: gt return {np.mean(gt):.2f}{spread}, success "
            f"{success}/{len(episodes)}, text return {text:.2f}{where}"
        )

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
            _say(line)
            last_t, last_steps, last_text = now, steps, text

    def _flush(self, sink: Outbox | EpisodeFile) -> None:
        """Waits up to `flush_timeout_s` for the learner to acknowledge what is pending."""
        waiting = len(sink)
        if waiting:
            _say(
                f"waiting up to {self.config.flush_timeout_s:g} s for {waiting} acknowledgement(s)"
            )
        left = sink.flush(self.config.flush_timeout_s)
        self._flushed = True
        if left:
            _say(f"{left} episode(s) were not acknowledged before shutdown", err=True)

    def _shutdown(self, sink: Outbox | EpisodeFile | None, scorer: RewardScorer | None) -> None:
        """Stops the sender (after a fatal error: without waiting), closes connections, envs."""
        if sink is not None:
            left = sink.flush(0.0)
            if left and not self._flushed:
                _say(f"{left} episode(s) were not acknowledged before shutdown", err=True)
        if scorer is not None:
            scorer.close()
        if self.link is not None:
            self.link.close()
        self._close_envs()
        s = self.stats
        _say(f"stopped: {s.env_steps} env steps, {s.episodes} episodes, {s.delivered} delivered")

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
        _say(str(e), err=True)
        return 2
    return actor.run(stop)


def build_parser() -> argparse.ArgumentParser:
    """`tadpole actor` flags, one per ActorConfig field."""
    parser = argparse.ArgumentParser(prog="tadpole actor", description=ActorConfig.__doc__)
    add_arguments(parser, ActorConfig)
    return parser


def run_from_args(args: argparse.Namespace) -> int:
    """Builds the config from parsed flags and runs it; SIGINT/SIGTERM stop it cleanly."""
    try:
        config = from_args(ActorConfig, args)
    except ValueError as e:
        _say(str(e), err=True)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        _say(
            f"{signal.Signals(signum).name}: finishing (the round in flight is dropped); "
            "signal again to quit at once"
        )
        stop.set()
        for sig in (signal.SIGINT, signal.SIGTERM):  # a second signal ends the process
            signal.signal(sig, signal.SIG_DFL)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    return run(config, stop)


def main(argv: list[str] | None = None) -> int:
    """`python -m tadpole.actor.process --env ... --reward-server ... --learner ...`."""
    logging.basicConfig(
        level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    return run_from_args(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
