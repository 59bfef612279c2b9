"""One table from exceptions to wire statuses, and one deadline helper (torch-free).

Every gRPC servicer (Score, the ScoreVideo stream, ScoreClip, the learner's Act) and every
HTTP route maps a failure through `status_for`, so one cause gives one answer everywhere: a
closed batcher is UNAVAILABLE / 503 on every path, a passed deadline DEADLINE_EXCEEDED / 504,
a full queue RESOURCE_EXHAUSTED / 429, bad input INVALID_ARGUMENT / 422 with its one-line
reason, and anything unexpected INTERNAL / 500 naming only the exception's type (the traceback
goes to the log, never to the client).

    exception                                gRPC                 HTTP  detail
    InvalidRequest, WireError                INVALID_ARGUMENT     422   its message
    QueueFull, SessionLimit                  RESOURCE_EXHAUSTED   429   its message; retry ...
    DeadlineExpired, TimeoutError            DEADLINE_EXCEEDED    504   deadline passed before ...
    CancelledError                           CANCELLED            499   cancelled
    BatcherClosed                            UNAVAILABLE          503   the server is shutting down
    NotReady                                 UNAVAILABLE          503   its message; retry
    anything else                            INTERNAL             500   <what> failed: <type>
"""

from __future__ import annotations

import logging
import time
from concurrent import futures
from dataclasses import dataclass
from typing import Any, NoReturn

from tadpole.common.batcher import BatcherClosed, DeadlineExpired, QueueFull
from tadpole.common.wire import WireError

log = logging.getLogger("tadpole.status")

NO_DEADLINE_S = 1e7
"""gRPC reports a call without a deadline as (practically) infinite time left; beyond this
many seconds (115 days) means none."""


class InvalidRequest(ValueError):
    """A request that cannot be served as sent; the message is one line, fit for a client."""


class SessionLimit(RuntimeError):
    """Every session slot is taken."""


class NotReady(RuntimeError):
    """The model is still loading (or failed to): retry later."""


@dataclass(frozen=True)
class Status:
    """One failure as both protocols answer it."""

    code: str
    """The grpc.StatusCode name, e.g. "INVALID_ARGUMENT"."""
    http: int
    """The HTTP status."""
    detail: str
    """One line for the client."""

    @property
    def retry_after(self) -> bool:
        """Whether an HTTP answer should carry Retry-After (the server is only busy)."""
        return self.code == "RESOURCE_EXHAUSTED"


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def status_for(error: BaseException, what: str = "scoring") -> Status:
    """The status of a failure (module table); `what` names the work in the generic details."""
    if isinstance(error, InvalidRequest | WireError):
        return Status("INVALID_ARGUMENT", 422, _one_line(str(error)))
    if isinstance(error, QueueFull | SessionLimit):
        return Status("RESOURCE_EXHAUSTED", 429, _one_line(f"{error}; retry with backoff"))
    if isinstance(error, DeadlineExpired | TimeoutError):  # futures.TimeoutError is TimeoutError
        return Status("DEADLINE_EXCEEDED", 504, f"deadline passed before {what}")
    if isinstance(error, futures.CancelledError):
        return Status("CANCELLED", 499, "cancelled")
    if isinstance(error, BatcherClosed):
        return Status("UNAVAILABLE", 503, "the server is shutting down")
    if isinstance(error, NotReady):
        return Status("UNAVAILABLE", 503, _one_line(f"{error}; retry"))
    return Status("INTERNAL", 500, f"{what} failed: {type(error).__name__}")


def abort(context: Any, error: BaseException, what: str = "scoring") -> NoReturn:
    """End a gRPC call with the error's status (logging the traceback if it is INTERNAL)."""
    import grpc

    status = status_for(error, what)
    if status.code == "INTERNAL":
        log.error("%s failed", what, exc_info=error)
    context.abort(grpc.StatusCode[status.code], status.detail)
    raise AssertionError("context.abort returned")  # grpc raises; a fake context may not


def deadline_of(context: Any) -> float | None:
    """A gRPC call's deadline as a time.monotonic() instant; None when it has none."""
    remaining = context.time_remaining()
    if remaining is None or remaining > NO_DEADLINE_S:
        return None
    return time.monotonic() + remaining


def time_left(deadline: float | None) -> float | None:
    """Seconds until a time.monotonic() deadline (maybe negative); None for no deadline."""
    return None if deadline is None else deadline - time.monotonic()
