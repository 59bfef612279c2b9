"""One table from exceptions to wire statuses, and one deadline helper (torch-free).

Every gRPC servicer (Score, the ScoreVideo stream, ScoreClip, the learner's Act) and every
HTTP route maps a failure through `status_for`, so one cause gives one answer everywhere: a
closed batcher is UNAVAILABLE / 503 on every path, a passed deadline DEADLINE_EXCEEDED / 504,
a full queue RESOURCE_EXHAUSTED / 429, bad input INVALID_ARGUMENT / 422 with its one-line
reason, and anything unexpected INTERNAL / 500 naming only the exception's type (the traceback
goes to the log, never to the client).

    exception                             gRPC                HTTP  detail
    InvalidRequest, WireError             INVALID_ARGUMENT    422   its message
    Unauthenticated                       UNAUTHENTICATED     401   its message
    QueueFull, SessionLimit, Overloaded   RESOURCE_EXHAUSTED  429   its message; retry with backoff
    Expired                               DEADLINE_EXCEEDED   504   its message
    DeadlineExpired, TimeoutError         DEADLINE_EXCEEDED   504   deadline passed before ...
    CancelledError                        CANCELLED           499   cancelled
    BatcherClosed, ShuttingDown           UNAVAILABLE         503   the server is shutting down
    NotReady                              UNAVAILABLE         503   its message; retry
    Unsupported                           FAILED_PRECONDITION 422   its message
    anything else                         INTERNAL            500   <what> failed: <type>

`Status.http` and `Status.headers` are the HTTP side (the status code, and Retry-After or
WWW-Authenticate where they belong); `Status.grpc_code` and `abort` the gRPC side. Details
are one line of at most `MAX_DETAIL_CHARS`, on both protocols.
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


class Unsupported(RuntimeError):
    """This server's scorer cannot do what was asked (explain with the clip scorer)."""


class Overloaded(RuntimeError):
    """A bound on calls, streams or bytes in flight is reached: refused at once."""


class Unauthenticated(PermissionError):
    """A missing, malformed or wrong token; the message says which."""


class ShuttingDown(RuntimeError):
    """The server is stopping: no new work."""


class Expired(TimeoutError):
    """A wait ran out; the message says which (e.g. a stream's idle limit)."""


MAX_DETAIL_CHARS = 300
"""Longest status detail sent, on both protocols."""


def one_line(text: object, limit: int = MAX_DETAIL_CHARS) -> str:
    """`text` on one line, cut to `limit` characters (ending in "...")."""
    s = " ".join(str(text).split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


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

    @property
    def headers(self) -> dict[str, str]:
        """The HTTP headers this answer carries (Retry-After, WWW-Authenticate), maybe none."""
        if self.retry_after:
            return {"Retry-After": "1"}
        if self.http == 401:
            missing = self.detail.startswith("missing token")
            return {"WWW-Authenticate": "Bearer" if missing else 'Bearer error="invalid_token"'}
        return {}

    @property
    def grpc_code(self) -> Any:
        """The grpc.StatusCode (grpc is imported only here, so HTTP-only users need not)."""
        import grpc

        return grpc.StatusCode[self.code]


def status_for(error: BaseException, what: str = "scoring") -> Status:
    """The status of a failure (module table); `what` names the work in the generic details."""
    if isinstance(error, InvalidRequest | WireError):
        return Status("INVALID_ARGUMENT", 422, one_line(error))
    if isinstance(error, Unauthenticated):
        return Status("UNAUTHENTICATED", 401, one_line(error))
    if isinstance(error, QueueFull | SessionLimit | Overloaded):
        return Status("RESOURCE_EXHAUSTED", 429, one_line(f"{error}; retry with backoff"))
    if isinstance(error, Expired):
        return Status("DEADLINE_EXCEEDED", 504, one_line(error))
    if isinstance(error, DeadlineExpired | TimeoutError):  # futures.TimeoutError is TimeoutError
        return Status("DEADLINE_EXCEEDED", 504, f"deadline passed before {what}")
    if isinstance(error, futures.CancelledError):
        return Status("CANCELLED", 499, "cancelled")
    if isinstance(error, BatcherClosed | ShuttingDown):
        return Status("UNAVAILABLE", 503, "the server is shutting down")
    if isinstance(error, NotReady):
        return Status("UNAVAILABLE", 503, one_line(f"{error}; retry"))
    if isinstance(error, Unsupported):
        return Status("FAILED_PRECONDITION", 422, one_line(error))
    return Status("INTERNAL", 500, f"{what} failed: {type(error).__name__}")


def abort(context: Any, error: BaseException, what: str = "scoring") -> NoReturn:
    """End a gRPC call with the error's status (logging the traceback if it is INTERNAL)."""
    status = status_for(error, what)
    if status.code == "INTERNAL":
        log.error("%s failed", what, exc_info=error)
    context.abort(status.grpc_code, status.detail)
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
