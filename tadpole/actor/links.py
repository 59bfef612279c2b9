"""The actor's links to its peers: the reward server (image Score requests, or one
Video-TADPoLe stream per episode), the learner (Act, PutEpisode, GetInfo), and the one retry
loop they share.

Retries live in one layer: every call here fails fast (the reward client is made with
`retry=False`, the learner channel has no retry policy) and `Retrier` alone retries it, with
capped exponential backoff and jitter, on the transient codes of
`tadpole.common.channels.RETRYABLE` only. INTERNAL and UNKNOWN stop the actor with the
server's reason: a deterministic failure would repeat forever with the same seeds.
"""

from __future__ import annotations

import random
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

import grpc
import numpy as np

from tadpole.actor.config import ActorConfig
from tadpole.common.channels import (
    RETRYABLE,
    Tls,
    auth_metadata,
    channel_credentials,
    describe,
)
from tadpole.common.episodes import Episode
from tadpole.common.scoring import FrameScorer
from tadpole.protos import learner_pb2, learner_pb2_grpc

T = TypeVar("T")

_MAX_MESSAGE_BYTES = 64 * 2**20
POLL_S = 0.1  # how often a blocked wait looks at the stop flag


class Stopped(Exception):
    """The actor was asked to stop while waiting; whatever was in flight is abandoned."""


class ActorError(RuntimeError):
    """A failure retrying cannot fix (bad settings, a peer that refuses our requests)."""


def say(message: str, *, err: bool = False) -> None:
    """One line for the person running the actor (progress on stdout, problems on stderr)."""
    print(f"tadpole actor: {message}", file=sys.stderr if err else sys.stdout, flush=True)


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


def wait_future(future: Future[T] | grpc.Future, stop: threading.Event) -> T:
    """The future's result; Stopped (after cancelling it) if `stop` is set first."""
    done = threading.Event()
    future.add_done_callback(lambda _: done.set())
    while not done.wait(POLL_S):
        if stop.is_set():
            future.cancel()
            raise Stopped
    return future.result()


class EitherEvent(threading.Event):
    """Set when either of two events is (read-only: `is_set` and `wait` only)."""

    def __init__(self, a: threading.Event, b: threading.Event) -> None:
        super().__init__()
        self._a, self._b = a, b

    def is_set(self) -> bool:
        return self._a.is_set() or self._b.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        until = None if timeout is None else time.monotonic() + timeout
        while not self.is_set():
            left = POLL_S if until is None else min(POLL_S, until - time.monotonic())
            if left <= 0:
                return False
            self._a.wait(left)
        return True


class Retrier:
    """Runs one kind of call until it succeeds, retrying RETRYABLE failures with backoff.

    Says once when a peer becomes unreachable and once when it is back, not on every attempt.
    """

    def __init__(self, peer: str, config: ActorConfig, rng: random.Random) -> None:
        self.peer = peer
        self._config = config
        self._rng = rng
        self.failures = 0  # failed attempts, over the actor's life
        self.last_error = ""

    def note_failure(self, what: str, error: grpc.RpcError) -> None:
        """Counts a failure the caller recovers from itself (a broken video stream)."""
        self.failures += 1
        self.last_error = f"{what}: {describe(error)}"
        say(f"{self.peer}: {self.last_error}; the episode will be replayed", err=True)

    def call(
        self,
        what: str,
        attempt: Callable[[], T],
        stop: threading.Event,
        *,
        also: tuple[type[Exception], ...] = (),
    ) -> T:
        """attempt() until it returns; ActorError for a non-retryable status; Stopped on stop.

        `also`: exception types (besides retryable RpcErrors) that mean "try again"."""
        backoff = Backoff(self._config.backoff_initial_s, self._config.backoff_max_s, self._rng)
        failing_since = 0.0
        while True:
            if stop.is_set():
                raise Stopped
            started = time.monotonic()
            try:
                result = attempt()
            except (grpc.RpcError, *also) as e:
                if stop.is_set():  # a normal finish closes channels under calls: no retry, no word
                    raise Stopped from None
                if isinstance(e, grpc.RpcError):
                    if e.code() not in RETRYABLE:
                        raise ActorError(f"{what} on {self.peer} failed: {describe(e)}") from None
                    self.last_error = f"{what}: {describe(e)}"
                else:
                    self.last_error = f"{what}: {type(e).__name__}: {e}"
                self.failures += 1
                if backoff.failures == 0:
                    failing_since = started
                    say(f"{self.peer}: {self.last_error}; retrying with backoff", err=True)
                backoff.wait(stop)
                continue
            if backoff.failures:
                waited = time.monotonic() - failing_since
                say(
                    f"{self.peer}: {what} works again after {backoff.failures} failed tries "
                    f"({waited:.1f} s)",
                    err=True,
                )
            return result


# --- the reward server --------------------------------------------------------------------------


def tls_setting(value: str | None) -> Tls:
    """An actor's `--reward-tls`/`--learner-tls`: unset is plaintext, 'system' the system
    roots, anything else a CA file."""
    if value is None:
        return False
    return True if value == "system" else value


def reward_client(config: ActorConfig) -> Any:
    """The actor's `tadpole.client.RewardClient`: no gRPC retries (`Retrier` is the one
    retry layer) and reconnects capped at the actor's longest backoff."""
    from tadpole.client import RewardClient

    addresses = [a.strip() for a in config.reward_server.split(",") if a.strip()]
    try:
        return RewardClient(
            addresses,
            token=config.reward_token,
            tls=tls_setting(config.reward_tls),
            timeout_s=config.reward_timeout_s,
            retry=False,
            max_reconnect_backoff_s=config.backoff_max_s,
        )
    except ValueError as e:  # a malformed address list or token
        raise ActorError(f"reward server {config.reward_server}: {e}") from None


class RewardScorer:
    """Image rewards: a `FrameScorer` (the reward server's client, or an in-process scorer in
    tests) called with the actor's retries.

    Requests run on one worker thread, in order, so the actor can step its envs while the
    server scores the previous step (`submit`). A failed request is retried with the same
    seeds, on the same channel (gRPC reconnects, capped at `backoff_max_s`).
    """

    def __init__(
        self,
        config: ActorConfig,
        rng: random.Random,
        scorer: FrameScorer,
        *,
        close: Callable[[], None] | None = None,
    ) -> None:
        self._retrier = Retrier(f"reward server {config.reward_server}", config, rng)
        self._scorer = scorer
        self._close = close
        self._closed = threading.Event()  # set by close(): a queued request gives up
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="tadpole-score")

    @property
    def failures(self) -> int:
        """Failed reward requests so far (each was retried)."""
        return self._retrier.failures

    def submit(
        self,
        frames: np.ndarray,
        prompt: str,
        seeds: Sequence[int],
        stop: threading.Event,
        **options: Any,
    ) -> Future[np.ndarray]:
        """Scores (N, H, W, 3) frames in the background: a future of (N,) float32 rewards.

        A failed request is retried with the same seeds (and `options`, the `FrameScorer`'s:
        noise_range, timestep_seeds, ...) until it succeeds or `stop` is set.
        """
        seed_list = [int(s) for s in seeds]
        return self._pool.submit(self._score, frames, prompt, seed_list, stop, options)

    def score(
        self,
        frames: np.ndarray,
        prompt: str,
        seeds: Sequence[int],
        stop: threading.Event,
        **options: Any,
    ) -> np.ndarray:
        """`submit` and wait: (N,) float32 rewards."""
        return wait_future(self.submit(frames, prompt, seeds, stop, **options), stop)

    def _score(
        self,
        frames: np.ndarray,
        prompt: str,
        seeds: list[int],
        stop: threading.Event,
        options: dict[str, Any],
    ) -> np.ndarray:
        """One Score request, retried; checks that the answer fits the request."""

        def attempt() -> np.ndarray:
            result = self._scorer.score(frames, prompt, seeds, **options)
            rewards = np.asarray(result.rewards, dtype=np.float32)
            if rewards.shape != (len(frames),) or [int(s) for s in result.seeds] != seeds:
                raise ActorError(
                    f"reward server answered {rewards.shape[0]} rewards (or other seeds) "
                    f"for {len(frames)} frames"
                )
            if not np.isfinite(rewards).all():
                raise ActorError(f"reward server returned non-finite rewards: {rewards}")
            return rewards

        return self._retrier.call("Score", attempt, EitherEvent(stop, self._closed))

    def close(self) -> None:
        """Closes the channel (cancelling a request in flight) and the worker thread."""
        self._closed.set()
        self._pool.shutdown(wait=False, cancel_futures=True)
        if self._close is not None:
            self._close()


class VideoEpisode:
    """One env's episode streamed to a Video-TADPoLe session: each frame sent once (and
    VAE-encoded once by the server), per-step rewards recorded as they become final.

    The frames are kept until the episode's rewards are all final. If the stream breaks (a
    reward-server restart), `finish` replays them to a new session with the same seed, which
    gives the same rewards, so each step's reward is recorded exactly once whatever happens.
    """

    def __init__(
        self, link: VideoLink, episode: int, seed: int, length: int, reset_frame: np.ndarray
    ) -> None:
        self._link = link
        self.episode = episode
        self.seed = seed
        self.length = length  # the episode's most steps (the session ends earlier if needed)
        self.offset = int(link.alignment == "reset")  # frames before step 0's frame
        self.frames: list[np.ndarray] = []
        self.rewards: dict[int, float] = {}
        self.replays = 0  # sessions opened again after a broken stream
        self._session: Any = None
        self._broken = False
        if self.offset:  # the authors' alignment: windows start at the reset frame o_0
            self.send(reset_frame)

    def _open(self) -> Any:
        return self._link.open(self.seed, self.length)

    def _take(self, finals: Sequence[tuple[int, float]]) -> None:
        for step, reward in finals:
            if step in self.rewards and self.rewards[step] != reward:
                raise ActorError(
                    f"episode {self.episode}: step {step}'s video reward changed on replay "
                    f"({self.rewards[step]} then {reward}); the server is not deterministic"
                )
            self.rewards[step] = reward

    def send(self, frame: np.ndarray) -> None:
        """Streams the next frame (o_0 first, then the frame rendered after each step); never
        waits for the server."""
        self.frames.append(frame)
        if self._broken:
            return  # replayed by finish()
        try:
            if self._session is None:
                self._session = self._open()
            self._take(self._session.send(frame))
        except grpc.RpcError as e:
            self._break(e)

    def _break(self, error: grpc.RpcError) -> None:
        """A failed stream: fatal unless retryable; otherwise finish() replays the episode."""
        if error.code() not in RETRYABLE:
            raise ActorError(f"video session on {self._link.peer}: {describe(error)}") from None
        self._link.retrier.note_failure("ScoreVideo", error)
        self._broken = True
        self._close_session()

    def finish(self, stop: threading.Event) -> np.ndarray:
        """Ends the episode: (T,) float32 final rewards, step k's at index k."""

        def attempt() -> np.ndarray:
            try:
                if self._broken or self._session is None:
                    self._close_session()
                    self.replays += int(self._broken)
                    self._broken = True  # until the replay is through
                    self._session = self._open()
                    for frame in self.frames:
                        if stop.is_set():
                            raise Stopped
                        self._take(self._session.send(frame))
                    self._broken = False
                self._take(self._session.end(timeout_s=self._link.timeout_s))
            except (grpc.RpcError, TimeoutError):
                self._broken = True  # the next attempt replays the frames
                self._close_session()
                raise
            except ActorError:
                raise
            except RuntimeError as e:  # the server closed the stream without finishing it
                raise ActorError(f"video session on {self._link.peer}: {e}") from None
            return self._rewards()

        try:
            return self._link.retrier.call("ScoreVideo", attempt, stop, also=(TimeoutError,))
        finally:
            self._close_session()

    def _rewards(self) -> np.ndarray:
        t = len(self.frames) - self.offset  # steps
        missing = [k for k in range(t) if k not in self.rewards]
        if missing or len(self.rewards) != t:
            raise ActorError(
                f"episode {self.episode}: the video session finished without the rewards of "
                f"steps {missing[:5]} (or with extra steps) for {t} steps"
            )
        rewards = np.array([self.rewards[k] for k in range(t)], np.float32)
        if not np.isfinite(rewards).all():
            raise ActorError(f"reward server returned non-finite video rewards: {rewards}")
        return rewards

    def _close_session(self) -> None:
        if self._session is not None:
            self._session.close()
            self._session = None

    def close(self) -> None:
        """Drops the episode (cancels its session)."""
        self._close_session()


def _has_alignment() -> bool:
    """Whether this video.proto lets a session name its alignment (servers without the field
    use the authors' "reset" alignment)."""
    from tadpole.protos import video_pb2

    return "alignment" in video_pb2.VideoStart.DESCRIPTOR.fields_by_name


class VideoLink:
    """Video-TADPoLe rewards: one streaming session per env episode on the reward client's
    channel (with its token and credentials), window n and stride from the config."""

    def __init__(
        self,
        config: ActorConfig,
        rng: random.Random,
        client: Any,
        prompt: str,
        window: int,
        stride: int,
        *,
        alignment: str = "reset",
        close: Callable[[], None] | None = None,
    ) -> None:
        self.peer = f"reward server {config.reward_server}"
        self.retrier = Retrier(self.peer, config, rng)
        self.timeout_s = config.reward_timeout_s
        self._client = client
        self._close = close
        self.prompt = prompt
        self.window = window
        self.stride = stride
        self.alignment = alignment
        """"reset": o_0 is sent first (the authors' windows); "step": the frame after step 0."""
        self.noise_level = "window" if config.noise_level == "frame" else "episode"
        """The session's draw of t: one per episode (the authors'), or per window (--noise-level
        frame)."""

    @property
    def failures(self) -> int:
        """Failed video calls so far (each episode affected was replayed)."""
        return self.retrier.failures

    def open(self, seed: int, length: int) -> Any:
        """A new session for one episode of at most `length` steps."""
        options = {"alignment": self.alignment} if _has_alignment() else {}
        if self.noise_level == "window":  # the server's default is one t per episode
            options["noise_level"] = "window"
        return self._client.video_session(
            self.prompt, self.window, self.stride, seed=seed, **options
        )

    def episode(
        self, episode: int, seed: int, length: int, reset_frame: np.ndarray
    ) -> VideoEpisode:
        """Starts streaming one env's episode from its reset frame (H, W, 3)."""
        return VideoEpisode(self, episode, seed, length, reset_frame)

    def close(self) -> None:
        if self._close is not None:
            self._close()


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
        options = [
            ("grpc.max_send_message_length", _MAX_MESSAGE_BYTES),
            ("grpc.max_receive_message_length", _MAX_MESSAGE_BYTES),
            ("grpc.initial_reconnect_backoff_ms", min(1000, max_backoff_ms)),
            ("grpc.min_reconnect_backoff_ms", min(1000, max_backoff_ms)),
            ("grpc.max_reconnect_backoff_ms", max_backoff_ms),
        ]
        try:
            credentials = channel_credentials(tls_setting(config.learner_tls))
        except ValueError as e:  # an unreadable or non-PEM CA file
            raise ActorError(f"learner {config.learner}: {e}") from None
        self._channel = (
            grpc.insecure_channel(config.learner, options=options)
            if credentials is None
            else grpc.secure_channel(config.learner, credentials, options=options)
        )
        self._stub = learner_pb2_grpc.LearnerServiceStub(self._channel)
        self._metadata = auth_metadata(config.learner_token)
        self.act_retries = Retrier(f"learner {config.learner}", config, rng)
        self.put_retries = Retrier(f"learner {config.learner}", config, rng)

    def _unary(self, method: Any, request: Any, stop: threading.Event) -> Any:
        """One call with the learner deadline that gives up when `stop` is set."""
        future = method.future(
            request, timeout=self._config.learner_timeout_s, metadata=self._metadata
        )
        return wait_future(future, stop)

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
