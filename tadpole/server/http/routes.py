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
from typing import TYPE_CHECKING, Any

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from google.protobuf import json_format
from prometheus_client import CONTENT_TYPE_LATEST
from pydantic.json_schema import models_json_schema
from starlette.concurrency import run_in_threadpool

import tadpole
from tadpole.common.auth import http_token_guard
from tadpole.common.batcher import http_caller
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
    HttpAdmission,
    await_result,
)
from tadpole.server.http.lifecycle import (
    LOADING,
    Served,
    TimeoutHeader,
    TimeoutQuery,
    deadline_of,
    error_response,
    remaining,
    serve_frames,
)
from tadpole.server.http.schemas import (
    CONTENT_TYPE,
    ERRORS,
    JSON,
    MEDIA_TYPES,
    MSGPACK,
    SCORE_BODY,
    Encoding,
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
        return error_response(422, detail)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.error("unexpected error on %s: %r", request.url.path, exc)
        return error_response(500, f"internal error: {type(exc).__name__}")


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
        timeout_s: TimeoutQuery = None,
        x_timeout_seconds: TimeoutHeader = None,
    ) -> Response:
        """One reward per frame with its align and rec terms (gRPC `Score`)."""
        deadline = deadline_of(time.monotonic(), timeout_s, x_timeout_seconds)

        def prepare(request: Request) -> tuple[Encoding, Encoding]:
            encoding = MEDIA_TYPES.get(media_type(request.headers.get("content-type")))
            if encoding is None:
                raise Reject(415, f"Content-Type must be {JSON} or {MSGPACK}")
            coding = request.headers.get("content-encoding", "identity").strip().lower()
            if coding != "identity":
                raise Reject(415, f"Content-Encoding {coding!r} is not supported")
            return encoding, response_encoding(request.headers.get("accept"), encoding)

        async def work(c: ScoringCore, body: bytes, encodings: tuple[Encoding, Encoding]) -> Served:
            encoding, answer = encodings
            if len(body) <= INLINE_DECODE_BYTES:
                job = to_job(body, encoding, c)
            else:
                job = await run_in_threadpool(to_job, body, encoding, c)
            left = remaining(deadline)
            try:
                future = c.submit(job, deadline, http_caller(request.headers, request.client))
            except Exception as e:  # QueueFull, BatcherClosed
                raise rejected(e) from None
            terms = await await_result(request, future, left)
            return Served(encode(terms, job, answer), CONTENT_TYPE[answer], job.n)

        return await serve_frames(
            request,
            kind="http",
            current=current,
            admission=admission,
            metrics=metrics,
            deadline=deadline,
            prepare=prepare,
            work=work,
        )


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
            return error_response(e.status, e.detail, e.headers)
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
