"""The actor's actions: from the learner (`LearnerLink`: Act, PutEpisode, GetInfo), or from a
local random policy; retried by `tadpole.actor.links`.
"""

from __future__ import annotations

import random
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import grpc
import numpy as np

from tadpole.actor.config import ActorConfig
from tadpole.actor.links import ActorError, Retrier, tls_setting, wait_future
from tadpole.common.channels import auth_metadata, channel_credentials
from tadpole.common.episodes import Episode
from tadpole.protos import learner_pb2, learner_pb2_grpc

_MAX_MESSAGE_BYTES = 64 * 2**20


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
