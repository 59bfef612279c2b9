"""One lifecycle for every HTTP request that sends frames to the scoring core (`/v1/score`,
`/v1/explain`): the same checks in the same order, the same bounds, the same release.

1. the core is loaded (else 503);
2. the route's own header checks (`prepare`: 415 and the like), before any body byte is read;
3. the body, read against the shared byte budget and the body timeout (a client that goes
   away is a cancel, 499);
4. an HTTP scoring slot (429 past `--http-max-inflight`), taken only now, or already at the
   head or the accept for a request that came whole (`guard`, `listener`);
5. the route's work (`work`: decode, submit, wait), with the deadline of `timeout_s` and
   `X-Timeout-Seconds` (the earlier wins; one already past is a 504 before any work);
6. whatever happened: the slot and the budget released, one metrics observation.
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable
from concurrent import futures
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Any

from fastapi import Header, Query, Request
from fastapi.responses import JSONResponse, Response
from starlette.requests import ClientDisconnect

from tadpole.common.batcher import DeadlineExpired
from tadpole.common.status import NotReady
from tadpole.server.http.codec import Reject, rejected
from tadpole.server.http.guard import BodyBudget, HttpAdmission, Ticket, read_body
from tadpole.server.metrics import Metrics

if TYPE_CHECKING:
    from tadpole.server.service import ScoringCore

LOADING = "the model is still loading"

TimeoutQuery = Annotated[
    float | None, Query(gt=0, allow_inf_nan=False, description="Deadline, seconds from arrival")
]
"""`?timeout_s=`: a frames route's deadline."""
TimeoutHeader = Annotated[
    float | None, Header(gt=0, allow_inf_nan=False, description="Deadline, seconds from arrival")
]
"""`X-Timeout-Seconds:`: the same deadline as a header (the earlier of the two wins)."""


@dataclass(frozen=True)
class Served:
    """A route's answer: the encoded body, its media type, and the frames it covered."""

    content: bytes | str
    media_type: str
    frames: int


def error_response(status: int, detail: str, headers: dict[str, str] | None = None) -> JSONResponse:
    """The one error body of the HTTP API: `{"detail": ...}`."""
    return JSONResponse({"detail": detail}, status_code=status, headers=headers)


def deadline_of(arrived: float, *timeouts: float | None) -> float | None:
    """The earliest of the given timeouts, as a time.monotonic() deadline (None: none)."""
    given = [t for t in timeouts if t is not None]
    return arrived + min(given) if given else None


def remaining(deadline: float | None) -> float | None:
    """Seconds left until `deadline`; `Reject` 504 if it has passed already."""
    if deadline is None:
        return None
    left = deadline - time.monotonic()
    if left <= 0:
        raise rejected(DeadlineExpired())
    return left


async def serve_frames(
    request: Request,
    *,
    kind: str,
    current: Callable[[], ScoringCore | None],
    admission: HttpAdmission,
    metrics: Metrics,
    deadline: float | None,
    prepare: Callable[[Request], Any],
    work: Callable[[ScoringCore, bytes, Any], Awaitable[Served]],
) -> Response:
    """Steps 1-6 of the module docstring; `kind` labels the metrics ("http", "http-explain")."""
    started = time.perf_counter()
    frames, status = 0, 500
    budget: BodyBudget | None = None
    slot: Ticket | None = getattr(request.state, "http_slot", None)  # taken at the head
    try:
        c = current()
        if c is None:
            raise rejected(NotReady(LOADING))
        context = prepare(request)
        budget = BodyBudget(c.admission)
        try:
            body = await read_body(
                request, c.config.max_message_bytes, budget, c.config.http_body_timeout_s
            )
        except ClientDisconnect:
            raise rejected(futures.CancelledError()) from None
        if slot is None:  # only now: a body still arriving holds no scoring slot
            slot = admission.ticket()
        remaining(deadline)
        served = await work(c, body, context)
        frames, status = served.frames, 200
        return Response(served.content, media_type=served.media_type)
    except Reject as e:
        status = e.status
        return error_response(e.status, e.detail, e.headers)
    finally:
        if slot is not None:
            slot.release()
        if budget is not None:
            budget.release()
        metrics.observe_request(kind, str(status), time.perf_counter() - started, frames)
