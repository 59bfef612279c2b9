"""The protocol every backend of a job implements, and what the driver watches through.

A backend starts the processes of one run, keeps them alive, and stops them; the driver
(`tadpole.job.run`) does the rest the same way for every backend: the plan, the progress, the
learner's "done", the final evaluation's episode count and the report.

    start(stop)            reward servers, learner, actors; returns once they run (or raises
                           Interrupted when `stop` is set, RunFailed when one cannot start)
    poll()                 restart or rescale what needs it; RunFailed when a process is gone
    stop_actors()          stop the training actors (each flushes to the learner first)
    evaluate(stop)         the final evaluation actor, run to its end; its exit code
    stop()                 actors, learner, servers, in that order; their exit codes
"""

from __future__ import annotations

import os
import threading
from typing import Any, Protocol


class RunFailed(RuntimeError):
    """A process of the run failed for good; the message says which and where its log is."""


class Interrupted(RuntimeError):
    """Ctrl-C or SIGTERM arrived while the backend waited."""


class Backend(Protocol):
    learner_address: str  # host:port, once start() returned

    def describe(self) -> list[str]: ...

    def start(self, stop: threading.Event) -> None: ...

    def poll(self) -> None: ...

    def stop_actors(self) -> None: ...

    def evaluate(self, stop: threading.Event) -> int: ...

    def stop(self) -> dict[str, int | None]: ...


class LearnerWatch:
    """The learner's LearnerInfo, polled over one channel (it reconnects across restarts).

    The learner owns "done": `info.trained` says its env steps are in and its updates done.
    """

    def __init__(self, address: str):
        import grpc

        from tadpole.common.auth import TOKEN_ENV
        from tadpole.common.channels import auth_metadata
        from tadpole.protos import learner_pb2_grpc

        self._channel = grpc.insecure_channel(address)
        self._stub = learner_pb2_grpc.LearnerServiceStub(self._channel)
        self._metadata = auth_metadata(os.environ.get(TOKEN_ENV) or None)  # the children's
        self.info: Any = None  # the last LearnerInfo

    def poll(self) -> Any:
        """The learner's info now (the last known while it restarts; None before any)."""
        import grpc

        from tadpole.protos import learner_pb2

        try:
            self.info = self._stub.GetInfo(
                learner_pb2.LearnerInfoRequest(), timeout=5.0, metadata=self._metadata
            )
        except grpc.RpcError as e:
            if e.code() in (grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.PERMISSION_DENIED):
                raise RunFailed(f"the learner refused the run's own call: {e.details()}") from None
        return self.info

    @property
    def steps(self) -> int:
        return int(self.info.env_steps) if self.info is not None else 0

    @property
    def trained(self) -> bool:
        return bool(self.info is not None and self.info.trained)

    def close(self) -> None:
        self._channel.close()
