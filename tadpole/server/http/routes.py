"""The HTTP routes: `create_app` builds the FastAPI app around a `ScoringCore` getter.

A thin shell like the gRPC servicer: decode the body (`codec`), validate it with the same
`ScoringCore.parse`, submit to the same batcher (one queue serves both protocols), encode the
answer in the request's encoding. Every failure of the core is answered through
`tadpole.common.status.status_for` (`codec.rejected`); the bounds on connections, bytes and
requests in progress are the connection guard's (`guard`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from concurrent import futures
from typing import TYPE_CHECKING, Annotated, Any

from fastapi import Depends, FastAPI, Header, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from google.protobuf import json_format
from prometheus_client import CONTENT_TYPE_LATEST
from pydantic.json_schema import models_json_schema
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

import tadpole
from tadpole.common.auth import http_token_guard
from tadpole.common.batcher import DeadlineExpired, http_caller
from tadpole.common.serve_config import ServeConfig
from tadpole.common.status import NotReady, one_line
from tadpole.server.http.codec import (
    Reject,
    encode,
    media_type,
    rejected,
    response_encoding,
    to_job,
)
from tadpole.server.http.explain import explain_route
from tadpole.server.http.guard import (
    BodyBudget,
    HttpAdmission,
    Ticket,
    await_result,
    read_body,
)
from tadpole.server.http.schemas import (
    CONTENT_TYPE,
    ERRORS,
    JSON,
    MEDIA_TYPES,
    MSGPACK,
    SCORE_BODY,
    Error,
    Health,
    Info,
    ScoreRequestJson,
    ScoreRequestMsgpack,
    ScoreResponse,
    state_limits,
)
from tadpole.server.metrics import Metrics

if TYPE_CHECKING:
    from tadpole.server.service import ScoringCore

log = logging.getLogger("tadpole.server.http")

INLINE_DECODE_BYTES = 1 << 20
"""Bodies up to this size are decoded on the event loop; larger ones in a worker thread."""

LOADING = "the model is still loading"

Core = Callable[[], "ScoringCore | None"]


def create_app(
    core: Core,
    *,
    metrics: Metrics | None = None,
    token: str | None = None,
    config: ServeConfig | None = None,
) -> FastAPI:
    """The HTTP app around `core()` (None while the model loads), sharing its batcher.

    With `token`, scoring and info need it as a bearer token (401 otherwise). The OpenAPI
    schema states `config`'s limits (the loaded core's, or the defaults, when not given).
    """
    metrics = metrics if metrics is not None else Metrics()
    app = FastAPI(
        title="TADPoLe reward service",
        version=tadpole.__version__,
        description="Dense RL rewards from a frozen text-to-image diffusion model: the HTTP "
        "face of tadpole.v1.RewardService (JSON or msgpack bodies).",
    )
    app.state.metrics = metrics

    def current() -> ScoringCore | None:
        c = core()
        if c is not None:
            metrics.attach(c)
        return c

    def depth() -> float:
        c = core()
        return 0.0 if c is None else float(c.batcher.depth)

    def inflight_limit() -> int:
        c = core()
        return (c.config if c is not None else config or ServeConfig()).http_max_inflight

    metrics.track_queue_depth(depth)
    admission = HttpAdmission(
        inflight_limit, lambda status: metrics.observe_request("http", str(status), 0.0, 0)
    )
    app.state.admission = admission  # HttpServer's connections refuse early through it
    _error_handlers(app, metrics)
    guard, unauthorized = _token_guard(token, metrics)
    _score_route(app, current, admission, metrics, guard, unauthorized)
    _info_routes(app, current, metrics, guard, unauthorized)
    explain_route(app, current, admission, metrics, guard, unauthorized)  # POST /v1/explain
    app.openapi = _openapi(app, core, config)  # type: ignore[method-assign]
    return app


def _error(status: int, detail: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"detail": detail}, status_code=status, headers=headers)


def _error_handlers(app: FastAPI, metrics: Metrics) -> None:
    """Invalid query or header parameters: 422 in one line; anything unexpected: 500."""

    @app.exception_handler(RequestValidationError)
    async def _invalid_params(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        first = errors[0]
        where = ".".join(str(p) for p in first.get("loc", ()) if p not in ("query", "header"))
        detail = one_line(f"{where}: {first.get('msg', 'invalid')}" if where else "invalid")
        if request.url.path == "/v1/score":
            metrics.observe_request("http", "422", 0.0, 0)
        return _error(422, detail)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.error("unexpected error on %s: %r", request.url.path, exc)
        return _error(500, f"internal error: {type(exc).__name__}")


def _token_guard(token: str | None, metrics: Metrics) -> tuple[list[Any], dict[int | str, Any]]:
    """The route dependencies and OpenAPI responses of the token check (none without one)."""
    if token is None:
        return [], {}

    def on_reject(path: str) -> None:
        if path == "/v1/score":
            metrics.observe_request("http", "401", 0.0, 0)

    responses: dict[int | str, Any] = {
        401: {"model": Error, "description": "Missing or wrong bearer token"}
    }
    return [Depends(http_token_guard(token, on_reject=on_reject))], responses


def _deadline(arrived: float, *timeouts: float | None) -> float | None:
    given = [t for t in timeouts if t is not None]
    return arrived + min(given) if given else None


def _score_route(
    app: FastAPI,
    current: Core,
    admission: HttpAdmission,
    metrics: Metrics,
    guard: list[Any],
    unauthorized: dict[int | str, Any],
) -> None:
    @app.post(
        "/v1/score",
        response_model=ScoreResponse,
        responses={**ERRORS, **unauthorized},
        openapi_extra=SCORE_BODY,
        summary="Score frames against a prompt",
        dependencies=guard,
    )
    async def score(
        request: Request,
        timeout_s: Annotated[
            float | None,
            Query(gt=0, allow_inf_nan=False, description="Deadline, seconds from arrival"),
        ] = None,
        x_timeout_seconds: Annotated[
            float | None,
            Header(gt=0, allow_inf_nan=False, description="Deadline, seconds from arrival"),
        ] = None,
    ) -> Response:
        """One reward per frame with its align and rec terms (gRPC `Score`)."""
        started = time.perf_counter()
        deadline = _deadline(time.monotonic(), timeout_s, x_timeout_seconds)
        frames, status = 0, 500
        budget: BodyBudget | None = None
        slot: Ticket | None = getattr(request.state, "http_slot", None)  # taken at the head
        try:
            c = current()
            if c is None:
                raise rejected(NotReady(LOADING))
            encoding = MEDIA_TYPES.get(media_type(request.headers.get("content-type")))
            if encoding is None:
                raise Reject(415, f"Content-Type must be {JSON} or {MSGPACK}")
            coding = request.headers.get("content-encoding", "identity").strip().lower()
            if coding != "identity":
                raise Reject(415, f"Content-Encoding {coding!r} is not supported")
            answer = response_encoding(request.headers.get("accept"), encoding)
            budget = BodyBudget(c.admission)
            try:
                body = await read_body(
                    request, c.config.max_message_bytes, budget, c.config.http_body_timeout_s
                )
            except ClientDisconnect:
                raise rejected(futures.CancelledError()) from None
            if slot is None:  # only now: a body still arriving holds no scoring slot
                slot = admission.ticket()
            if len(body) <= INLINE_DECODE_BYTES:
                job = to_job(body, encoding, c)
            else:
                job = await run_in_threadpool(to_job, body, encoding, c)
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                raise rejected(DeadlineExpired())
            try:
                future = c.submit(job, deadline, http_caller(request.headers, request.client))
            except Exception as e:  # QueueFull, BatcherClosed
                raise rejected(e) from None
            terms = await await_result(request, future, remaining)
            content = encode(terms, job, answer)
            frames, status = job.n, 200
            return Response(content, media_type=CONTENT_TYPE[answer])
        except Reject as e:
            status = e.status
            return _error(e.status, e.detail, e.headers)
        finally:
            if slot is not None:
                slot.release()
            if budget is not None:
                budget.release()
            metrics.observe_request("http", str(status), time.perf_counter() - started, frames)


def _info_routes(
    app: FastAPI,
    current: Core,
    metrics: Metrics,
    guard: list[Any],
    unauthorized: dict[int | str, Any],
) -> None:
    @app.get(
        "/v1/info",
        response_model=Info,
        responses={503: ERRORS[503], **unauthorized},
        dependencies=guard,
    )
    async def info() -> Response:
        """Models, defaults, limits and version (gRPC `GetInfo`)."""
        c = current()
        if c is None:
            e = rejected(NotReady(LOADING))
            return _error(e.status, e.detail, e.headers)
        body = json_format.MessageToDict(
            c.info(), preserving_proto_field_name=True, always_print_fields_with_no_presence=True
        )
        return JSONResponse(body)

    @app.get("/healthz", response_model=Health, responses={503: {"model": Health}})
    async def healthz() -> Response:
        """SERVING once the model is loaded and warmed up, NOT_SERVING before."""
        if current() is None:
            return JSONResponse({"status": "NOT_SERVING"}, status_code=503)
        return JSONResponse({"status": "SERVING"})

    @app.get(
        "/metrics",
        response_class=Response,
        responses={200: {"content": {CONTENT_TYPE_LATEST: {}}, "description": "Prometheus"}},
    )
    async def prometheus() -> Response:
        """Prometheus metrics (text exposition format)."""
        current()
        return Response(metrics.render(), media_type=CONTENT_TYPE_LATEST)


def _openapi(app: FastAPI, core: Core, config: ServeConfig | None) -> Callable[[], dict[str, Any]]:
    """The schema builder: FastAPI's, plus both score bodies and the server's limits."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(
                title=app.title,
                version=app.version,
                description=app.description,
                routes=app.routes,
            )
            _, defs = models_json_schema(
                [(ScoreRequestJson, "validation"), (ScoreRequestMsgpack, "validation")],
                ref_template="#/components/schemas/{model}",
            )
            schemas = schema.setdefault("components", {}).setdefault("schemas", {})
            schemas.update(defs["$defs"])
            c = core()
            limits_from = config or (c.config if c is not None else ServeConfig())
            timesteps = c.scorer.info.num_train_timesteps if c is not None else 1000
            state_limits(schemas, limits_from, timesteps)
            app.openapi_schema = schema
        return app.openapi_schema

    return openapi
