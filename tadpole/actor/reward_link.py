"""The actor's link to the reward server: image Score requests (`RewardScorer`), or one
Video-TADPoLe stream per episode (`VideoLink`, `VideoEpisode`); retried by `tadpole.actor.links`.
"""

from __future__ import annotations

import random
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import grpc
import numpy as np

from tadpole.actor.config import ActorConfig
from tadpole.actor.links import ActorError, EitherEvent, Retrier, Stopped, tls_setting, wait_future
from tadpole.common.channels import RETRYABLE, describe
from tadpole.common.scoring import FrameScorer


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
