"""The LearnerService's gRPC face of a `Learner`: request validation and status codes; Act
requests batched through a `DynamicBatcher` into one plan.
"""

from __future__ import annotations

import grpc
import numpy as np

import tadpole
from tadpole.common.batcher import DynamicBatcher
from tadpole.common.episodes import EpisodeError, decode_episode
from tadpole.common.status import InvalidRequest, NotReady, abort, deadline_of, time_left
from tadpole.learner.config import LearnConfig
from tadpole.learner.core import Learner, _ActItem
from tadpole.protos import learner_pb2, learner_pb2_grpc

SERVICE_NAME = "tadpole.v1.LearnerService"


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
