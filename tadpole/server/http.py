"""The HTTP reward endpoint (FastAPI): the same scoring as gRPC, with JSON or msgpack bodies.

A thin shell like the gRPC servicer: it decodes the body, validates it with the same
`ScoringCore.parse`, submits to the same batcher (one queue serves both protocols), and encodes
the answer in the request's encoding. Bad input gets a status with a one-line reason
(`{"detail": "..."}`), never a traceback. Routes:

- `POST /v1/score`: `application/json` (frames as base64) or `application/msgpack` (frames as
  raw bytes), keys named as in `protos/reward.proto`'s `ScoreRequest`.
- `GET /v1/info`: `GetInfo` as proto3 JSON.
- `GET /healthz`: 200 `SERVING` once the model is loaded, 503 `NOT_SERVING` before.
- `GET /metrics`: Prometheus text, from a per-`Metrics` registry.
- `GET /docs`, `/openapi.json`: the OpenAPI description of all of the above.

With a token (`create_app(..., token=...)`), `/v1/score` and `/v1/info` need
`Authorization: Bearer <token>` (else 401); health, metrics and the docs stay open (see
`tadpole.server.auth` for why). `HttpServer` serves HTTPS given a certificate and key.

Nothing on this endpoint is ever unpickled; msgpack is unpacked with size limits and no ext
types.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import json
import logging
import threading
import time
from collections.abc import Callable
from concurrent import futures
from typing import Annotated, Any, Literal

import msgpack
import uvicorn
from fastapi import Depends, FastAPI, Header, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from google.protobuf import json_format
from prometheus_client import CONTENT_TYPE_LATEST
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from pydantic.json_schema import models_json_schema
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

import tadpole
from tadpole.common.serve_config import ServeConfig
from tadpole.common.status import status_for
from tadpole.server.auth import http_token_guard, read_tls_files
from tadpole.server.metrics import Metrics
from tadpole.server.requests import MAX_WEIGHT, InvalidRequest, merge_reward_values
from tadpole.server.reward import VARIANTS
from tadpole.server.scorer import FrameTerms, ScoreJob
from tadpole.server.service import ScoringCore
from tadpole.server.transport import MAX_DETAIL_CHARS, Admission

log = logging.getLogger("tadpole.server.http")

Encoding = Literal["json", "msgpack"]

JSON = "application/json"
MSGPACK = "application/msgpack"
_MEDIA_TYPES: dict[str, Encoding] = {
    JSON: "json",
    MSGPACK: "msgpack",
    "application/x-msgpack": "msgpack",
    "application/vnd.msgpack": "msgpack",
}
_CONTENT_TYPE: dict[Encoding, str] = {"json": JSON, "msgpack": MSGPACK}

INLINE_DECODE_BYTES = 1 << 20
"""Bodies up to this size are decoded on the event loop; larger ones in a worker thread."""

LOADING = "the model is still loading; retry"


# --- bodies (also the OpenAPI schemas) -----------------------------------------------------

Int32 = Annotated[int, Field(ge=-(2**31), lt=2**31)]
UInt32 = Annotated[int, Field(ge=0, lt=2**32)]
UInt64 = Annotated[int, Field(ge=0, lt=2**64)]


class _Strict(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid")


class NoiseRange(_Strict):
    """An integer noise-level range [low, high) for the diffusion timestep t."""

    low: Int32
    high: Int32


class RewardParams(_Strict):
    """The reward parameters as one object (gRPC's RewardParams); each absent: the default."""

    noise_range: NoiseRange | None = None
    w_align: float | None = None
    w_rec: float | None = None
    noise_samples: UInt32 = 0
    variant: str | None = None
    negative_prompt: str | None = None

    def values(self) -> dict[str, Any]:
        nr = self.noise_range
        return {
            "noise_range": None if nr is None else (nr.low, nr.high),
            "w_align": self.w_align,
            "w_rec": self.w_rec,
            "noise_samples": self.noise_samples,
            "variant": self.variant or None,
            "negative_prompt": self.negative_prompt or None,
        }


class _ScoreRequestFields(_Strict):
    prompt: str = Field(
        description='Text prompt, e.g. "a person standing". Non-empty, at most '
        "limits.max_prompt_chars characters."
    )
    shape: list[Int32] = Field(description="(N, H, W, 3).")
    seeds: list[UInt64] = Field(
        default_factory=list,
        description="Empty (the server draws seeds and returns them) or one per frame. The "
        "same frame, prompt, seed and model give the same reward alone or in any batch.",
    )
    noise_range: NoiseRange | None = Field(
        default=None, description="Noise-level range; absent or null: the server default."
    )
    timestep_seeds: list[UInt64] = Field(
        default_factory=list,
        description="Empty (a frame's noise levels come from its seed) or one per frame: the "
        "frame's noise levels come from this seed, its source noise still from its seed. Frames "
        "sharing one share their noise levels (one per episode: one t per episode).",
    )
    w_align: float | None = Field(
        default=None, description="Weight of symlog(w_align * align); absent: server default."
    )
    w_rec: float | None = Field(
        default=None, description="Weight of symlog(w_rec * rec); absent: server default."
    )
    noise_samples: UInt32 = Field(
        default=0, description="Noise draws per frame, averaged; 0: the server default."
    )
    variant: str | None = Field(
        default=None,
        description="Reward variant: paper (the paper's weighted sum), rec (symlog(w_rec * rec)) "
        "or contrastive (symlog(w_rec * (rec - rec_negative))); absent or empty: server default.",
    )
    negative_prompt: str | None = Field(
        default=None,
        description="The contrastive variant's other prompt (required there, refused otherwise).",
    )
    params: RewardParams | None = Field(
        default=None,
        description="The reward parameters as one object, as gRPC's ScoreRequest.params: each "
        "one set here replaces its field above; one set in both places is refused.",
    )


class ScoreRequestJson(_ScoreRequestFields):
    """`POST /v1/score` as `application/json`."""

    frames: str = Field(
        description="Standard padded base64 of N*H*W*3 bytes of uint8 RGB, row-major (N, H, W, 3)."
    )


class ScoreRequestMsgpack(_ScoreRequestFields):
    """`POST /v1/score` as `application/msgpack`: the JSON body's keys; frames as msgpack bin."""

    frames: bytes = Field(
        description="N*H*W*3 bytes of uint8 RGB, row-major (N, H, W, 3), as msgpack bin."
    )


class ScoreResponse(BaseModel):
    """One value per frame, in request order (the same body as JSON or as msgpack)."""

    rewards: list[float]
    align: list[float]
    rec: list[float]
    seeds: list[UInt64] = Field(description="The seeds used (the request's or the server's).")
    timesteps: list[int] = Field(
        description="The noise level each frame was scored at (its first draw)."
    )
    rec_negative: list[float] = Field(
        default_factory=list,
        description="rec under the negative prompt (contrastive variant only, else empty).",
    )


class Error(BaseModel):
    """Why a request failed, in one line."""

    detail: str


class Health(BaseModel):
    status: Literal["SERVING", "NOT_SERVING"]


class InfoLimits(BaseModel):
    max_batch: int
    max_request_frames: int
    max_frame_side: int
    max_prompt_chars: int
    max_noise_samples: int
    max_message_bytes: str = Field(description="uint64, a decimal string (proto3 JSON).")
    max_queue: int
    max_delay_ms: float


class Info(BaseModel):
    """`GetInfo` in proto3 JSON (field names as in reward.proto)."""

    version: str
    scorer: str
    model: str
    dtype: str
    device: str
    resolution: int
    prediction_type: str
    num_train_timesteps: int
    w_align: float
    w_rec: float
    noise_range: NoiseRange
    noise_samples: int
    limits: InfoLimits
    variant: str = Field(description="Default reward variant: paper | rec | contrastive.")
    negative_prompt: str = Field(
        default="", description="Default negative prompt of the contrastive variant ('': none)."
    )


# --- decoding ------------------------------------------------------------------------------


class _Reject(Exception):
    """An HTTP error with a one-line reason."""

    def __init__(self, status: int, detail: str, headers: dict[str, str] | None = None):
        super().__init__(detail)
        self.status = status
        self.detail = _one_line(detail)
        self.headers = headers


def _rejected(error: Exception) -> _Reject:
    """A failure as the shared status table answers it (`tadpole.common.status`)."""
    status = status_for(error)
    if status.code == "INTERNAL":
        log.error("scoring failed", exc_info=error)
    return _Reject(status.http, status.detail, {"Retry-After": "1"} if status.retry_after else None)


def _one_line(text: str, limit: int = MAX_DETAIL_CHARS) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _media_type(value: str | None) -> str:
    return (value or "").split(";", 1)[0].strip().lower()


def _validation_reason(e: ValidationError) -> str:
    errors = e.errors(include_url=False)
    first = errors[0]
    where = ".".join(str(part) for part in first["loc"])
    reason = f"{where}: {first['msg']}" if where else first["msg"]
    return reason + (f" (and {len(errors) - 1} more)" if len(errors) > 1 else "")


def _no_ext(code: int, data: bytes) -> Any:
    raise ValueError(f"msgpack ext type {code} is not accepted")


def _decode_body(body: bytes, encoding: Encoding, core: ScoringCore) -> _ScoreRequestFields:
    """Body bytes -> a type-checked request, or _Reject(422)."""
    try:
        if encoding == "json":
            return ScoreRequestJson.model_validate_json(body)
        limits, config = core.config.limits, core.config
        try:
            obj = msgpack.unpackb(
                body,
                raw=False,
                strict_map_key=True,
                use_list=True,
                ext_hook=_no_ext,
                max_bin_len=config.max_message_bytes,
                max_str_len=4 * limits.max_prompt_chars,  # UTF-8: at most 4 bytes a character
                max_array_len=max(4, limits.max_request_frames),
                max_map_len=len(ScoreRequestMsgpack.model_fields),
            )
        except Exception as e:  # msgpack's errors: ValueError subclasses, TypeError
            raise _Reject(422, f"body is not valid msgpack for this server: {e}") from None
        return ScoreRequestMsgpack.model_validate(obj)
    except ValidationError as e:
        raise _Reject(422, _validation_reason(e)) from None
    except RecursionError:
        raise _Reject(422, "body is nested too deeply") from None


def _to_job(body: bytes, encoding: Encoding, core: ScoringCore) -> ScoreJob:
    """Decode and validate a score body exactly as gRPC does (`ScoringCore.parse`)."""
    request = _decode_body(body, encoding, core)
    if isinstance(request, ScoreRequestJson):
        try:
            frames = base64.b64decode(request.frames, validate=True)
        except (binascii.Error, ValueError):
            raise _Reject(422, "frames: not valid base64 (standard alphabet, padded)") from None
    else:
        assert isinstance(request, ScoreRequestMsgpack)
        frames = request.frames
    own = RewardParams(
        noise_range=request.noise_range,
        w_align=request.w_align,
        w_rec=request.w_rec,
        noise_samples=request.noise_samples,
        variant=request.variant,
        negative_prompt=request.negative_prompt,
    ).values()
    try:
        inner = None if request.params is None else request.params.values()
        reward = merge_reward_values(own, inner)
        return core.parse(
            prompt=request.prompt,
            frames=frames,
            shape=request.shape,
            seeds=request.seeds,
            timestep_seeds=request.timestep_seeds,
            **reward,
        )
    except InvalidRequest as e:
        raise _rejected(e) from None


def _is_q_zero(param: str) -> bool:
    name, _, value = param.partition("=")
    if name.strip().lower() != "q":
        return False
    try:
        return float(value) == 0.0
    except ValueError:
        return False


def _response_encoding(accept: str | None, request_encoding: Encoding) -> Encoding:
    """The request's encoding unless Accept asks for the other one; _Reject(406) if neither."""
    if not accept:
        return request_encoding
    allowed: set[str] = set()
    for item in accept.split(","):
        media, *params = (p.strip() for p in item.split(";"))
        if not any(_is_q_zero(p) for p in params):
            allowed.add(media.lower())
    if {"*/*", "application/*", _CONTENT_TYPE[request_encoding]} & allowed:
        return request_encoding
    for media, encoding in _MEDIA_TYPES.items():
        if media in allowed:
            return encoding
    raise _Reject(406, f"Accept allows neither {JSON} nor {MSGPACK}")


def _encode(terms: FrameTerms, job: ScoreJob, encoding: Encoding) -> bytes:
    payload = {
        "rewards": terms.reward.tolist(),
        "align": terms.align.tolist(),
        "rec": terms.rec.tolist(),
        "seeds": job.seeds.tolist(),
        "timesteps": terms.timesteps.tolist(),
        "rec_negative": [] if terms.rec_negative is None else terms.rec_negative.tolist(),
    }
    if encoding == "msgpack":
        return msgpack.packb(payload, use_bin_type=True)
    try:
        return json.dumps(payload, allow_nan=False, separators=(",", ":")).encode()
    except ValueError:
        raise _Reject(
            500, "the scorer returned non-finite values, which JSON cannot carry (use msgpack)"
        ) from None


class _BodyBudget:
    """The request bytes one body holds in the server's `Admission` budget (released once)."""

    def __init__(self, admission: Admission):
        self.admission = admission
        self.held = 0

    def take(self, n: int) -> None:
        refused = self.admission.try_bytes(n)
        if refused is not None:
            raise _Reject(429, f"{refused}; retry with backoff", {"Retry-After": "1"})
        self.held += n

    def release(self) -> None:
        self.admission.release_bytes(self.held)
        self.held = 0


async def _read_body(request: Request, limit: int, budget: _BodyBudget, timeout_s: float) -> bytes:
    """The whole body, or _Reject: 413 as soon as it is known to exceed `limit` bytes, 429
    when the server holds too many request bytes already, 408 if not in within `timeout_s`."""
    header = request.headers.get("content-length")
    declared = int(header) if header is not None and header.isdigit() else None
    known = declared is not None
    if declared is not None:
        if declared > limit:
            raise _Reject(413, f"body of {declared} bytes exceeds the {limit}-byte limit")
        budget.take(declared)

    async def read() -> bytes:
        chunks, size = [], 0
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit:
                raise _Reject(413, f"body exceeds the {limit}-byte limit")
            if not known:
                budget.take(len(chunk))
            chunks.append(chunk)
        return b"".join(chunks)

    try:
        return await asyncio.wait_for(read(), timeout_s)
    except TimeoutError:
        raise _Reject(408, f"the body was not received within {timeout_s:g} s") from None


async def _until_disconnected(request: Request) -> None:
    """Return when the client hangs up (the body has been read: only that message is left)."""
    try:
        while (await request.receive())["type"] != "http.disconnect":
            pass
    except Exception:  # cannot watch this connection: never report a disconnect
        await asyncio.Event().wait()


async def _result(
    request: Request, future: futures.Future[FrameTerms], timeout: float | None
) -> FrameTerms:
    """Await the batcher's future; dropping the work if the client leaves or time runs out."""
    result = asyncio.wrap_future(future)
    gone: asyncio.Future[Any] = asyncio.ensure_future(_until_disconnected(request))
    try:
        done, _ = await asyncio.wait(
            {result, gone}, timeout=timeout, return_when=asyncio.FIRST_COMPLETED
        )
    finally:
        gone.cancel()
    if result not in done:
        result.cancel()  # cancels `future` too, so the batcher skips it if not yet started
        if gone in done:
            raise _Reject(499, "client disconnected")
        raise _Reject(504, "deadline passed before scoring")
    if result.cancelled():
        raise _Reject(503, "the request was cancelled")
    try:
        return result.result()
    except Exception as e:
        raise _rejected(e) from None


def _error(status: int, detail: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"detail": detail}, status_code=status, headers=headers)


# --- the app -------------------------------------------------------------------------------

_ERRORS: dict[int | str, dict[str, Any]] = {
    406: {"model": Error, "description": "Accept allows neither JSON nor msgpack"},
    408: {"model": Error, "description": "The body did not arrive in time"},
    413: {"model": Error, "description": "Body larger than limits.max_message_bytes"},
    415: {"model": Error, "description": "Content-Type is neither JSON nor msgpack"},
    422: {"model": Error, "description": "Invalid request, with the one-line reason"},
    429: {
        "model": Error,
        "description": "The batcher's queue is full, or the server holds too many request "
        "bytes; back off and retry",
    },
    503: {"model": Error, "description": "The model is still loading (or the server stopping)"},
    504: {"model": Error, "description": "The deadline passed before the frames were scored"},
}

_SCORE_BODY = {
    "requestBody": {
        "required": True,
        "description": "The keys of reward.proto's ScoreRequest. As JSON, frames is base64; "
        "as msgpack (application/msgpack) the same keys, with frames as raw bytes (bin).",
        "content": {
            JSON: {"schema": {"$ref": "#/components/schemas/ScoreRequestJson"}},
            MSGPACK: {"schema": {"$ref": "#/components/schemas/ScoreRequestMsgpack"}},
        },
    },
    "responses": {
        "200": {
            "description": "One reward per frame with its terms, in the request's encoding "
            "(or the one Accept asks for).",
            "content": {MSGPACK: {"schema": {"$ref": "#/components/schemas/ScoreResponse"}}},
        }
    },
}


def create_app(
    core: Callable[[], ScoringCore | None],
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
    guard, unauthorized = _token_guard(token, metrics)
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

    metrics.track_queue_depth(depth)

    @app.exception_handler(RequestValidationError)
    async def _invalid_params(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        first = errors[0]
        where = ".".join(str(p) for p in first.get("loc", ()) if p not in ("query", "header"))
        detail = _one_line(f"{where}: {first.get('msg', 'invalid')}" if where else "invalid")
        if request.url.path == "/v1/score":
            metrics.observe_request("http", "422", 0.0, 0)
        return _error(422, detail)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.error("unexpected error on %s: %r", request.url.path, exc)
        return _error(500, f"internal error: {type(exc).__name__}")

    @app.post(
        "/v1/score",
        response_model=ScoreResponse,
        responses={**_ERRORS, **unauthorized},
        openapi_extra=_SCORE_BODY,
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
        arrived = time.monotonic()
        timeouts = [t for t in (timeout_s, x_timeout_seconds) if t is not None]
        deadline = arrived + min(timeouts) if timeouts else None
        frames, status = 0, 500
        budget: _BodyBudget | None = None
        try:
            c = current()
            if c is None:
                raise _Reject(503, LOADING)
            encoding = _MEDIA_TYPES.get(_media_type(request.headers.get("content-type")))
            if encoding is None:
                raise _Reject(415, f"Content-Type must be {JSON} or {MSGPACK}")
            coding = request.headers.get("content-encoding", "identity").strip().lower()
            if coding != "identity":
                raise _Reject(415, f"Content-Encoding {coding!r} is not supported")
            answer = _response_encoding(request.headers.get("accept"), encoding)
            budget = _BodyBudget(c.admission)
            try:
                body = await _read_body(
                    request, c.config.max_message_bytes, budget, c.config.http_body_timeout_s
                )
            except ClientDisconnect:
                raise _Reject(499, "client disconnected") from None
            if len(body) <= INLINE_DECODE_BYTES:
                job = _to_job(body, encoding, c)
            else:
                job = await run_in_threadpool(_to_job, body, encoding, c)
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                raise _Reject(504, "deadline passed before scoring")
            try:
                future = c.submit(job, deadline)
            except Exception as e:  # QueueFull, BatcherClosed
                raise _rejected(e) from None
            terms = await _result(request, future, remaining)
            content = _encode(terms, job, answer)
            frames, status = job.n, 200
            return Response(content, media_type=_CONTENT_TYPE[answer])
        except _Reject as e:
            status = e.status
            return _error(e.status, e.detail, e.headers)
        finally:
            if budget is not None:
                budget.release()
            metrics.observe_request("http", str(status), time.perf_counter() - started, frames)

    @app.get(
        "/v1/info",
        response_model=Info,
        responses={503: _ERRORS[503], **unauthorized},
        dependencies=guard,
    )
    async def info() -> Response:
        """Models, defaults, limits and version (gRPC `GetInfo`)."""
        c = current()
        if c is None:
            return _error(503, LOADING)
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

    app.openapi = openapi  # type: ignore[method-assign]
    return app


def state_limits(schemas: dict[str, Any], config: ServeConfig, timesteps: int = 1000) -> None:
    """Write the server's limits into the score bodies' JSON schemas, in place.

    A request that breaks a per-field limit is then schema-invalid too. What JSON Schema
    cannot say (frames must hold N*H*W*3 bytes, seeds are none or N, low < high, and
    negative_prompt goes with the contrastive variant only) is stated in the descriptions.
    """
    limits = config.limits
    side = {"type": "integer", "minimum": 1, "maximum": limits.max_frame_side}
    weight = {"type": "number", "minimum": 0, "maximum": MAX_WEIGHT}
    chars = limits.max_prompt_chars
    text = {"type": "string", "minLength": 1, "maxLength": chars, "pattern": r"\S"}
    for name in ("ScoreRequestJson", "ScoreRequestMsgpack"):
        props = schemas[name]["properties"]
        props["prompt"].update(text)
        props["shape"].update(
            minItems=4,
            maxItems=4,
            prefixItems=[
                {"type": "integer", "minimum": 1, "maximum": limits.max_request_frames},
                side,
                side,
                {"type": "integer", "const": 3},
            ],
            description="(N, H, W, 3): N in [1, max_request_frames], H and W in [1, "
            "max_frame_side]; frames must hold exactly N*H*W*3 bytes.",
        )
        props["seeds"]["maxItems"] = limits.max_request_frames
        props["seeds"]["description"] += " Either none or exactly N."
        props["timestep_seeds"]["maxItems"] = limits.max_request_frames
        props["w_align"]["anyOf"][0] = dict(weight)
        props["w_rec"]["anyOf"][0] = dict(weight)
        props["noise_samples"]["maximum"] = min(limits.max_noise_samples, config.max_batch)
        props["variant"]["anyOf"][0] = {"type": "string", "enum": ["", *VARIANTS]}
        props["negative_prompt"]["anyOf"][0] = {
            "type": "string",
            "maxLength": limits.max_prompt_chars,
        }
        props["negative_prompt"]["description"] += (
            " Non-blank with the contrastive variant (unless the server has a default); "
            "absent, null or empty otherwise."
        )
        frames = props["frames"]
        if name == "ScoreRequestJson":
            frames["maxLength"] = 4 * -(-config.max_message_bytes // 3)
            frames["pattern"] = "^[A-Za-z0-9+/]*={0,2}$"
        else:
            frames["maxLength"] = config.max_message_bytes
    bounds = {"type": "integer", "minimum": 0, "maximum": timesteps}
    schemas["NoiseRange"]["properties"]["low"].update(bounds)
    schemas["NoiseRange"]["properties"]["high"].update(bounds)
    schemas["NoiseRange"]["description"] += f" 0 <= low < high <= {timesteps}."


def _token_guard(token: str | None, metrics: Metrics) -> tuple[list[Any], dict[int | str, Any]]:
    """The route dependencies and OpenAPI responses of the token check (none without one)."""
    if token is None:
        return [], {}

    def rejected(path: str) -> None:
        if path == "/v1/score":
            metrics.observe_request("http", "401", 0.0, 0)

    responses: dict[int | str, Any] = {
        401: {"model": Error, "description": "Missing or wrong bearer token"}
    }
    return [Depends(http_token_guard(token, on_reject=rejected))], responses


# --- serving -------------------------------------------------------------------------------


class _RateLimitedLog:
    """Logs one line per `every_s` at most, counting what it held back (no tracebacks)."""

    def __init__(self, every_s: float = 10.0):
        self.every_s = every_s
        self._last = -float("inf")
        self._held = 0

    def __call__(self, message: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._last < self.every_s:
            self._held += 1
            return
        held, self._held, self._last = self._held, 0, now
        suffix = f" ({held} more like it not logged)" if held else ""
        log.warning(message + suffix, *args)


def guarded_protocol(
    header_timeout_s: float, body_timeout_s: float, max_connections: int
) -> type[asyncio.Protocol]:
    """uvicorn's h11 protocol with the bounds a server facing hostile clients needs.

    - A connection must send a complete request head within `header_timeout_s` of opening,
      or of its previous response (keep-alive), else it is closed: half-sent heads are not
      held forever.
    - A body still arriving `body_timeout_s` + 5 s after its head closes the connection (the
      score route answers 408 at `body_timeout_s` already; this also covers routes that do not
      read their body).
    - Past `max_connections` open connections, a new one is closed as soon as it is accepted.
    Refusals are logged at most once per 10 s, as one line.
    """
    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    refused_log = _RateLimitedLog()
    timeout_log = _RateLimitedLog()

    class GuardedH11Protocol(H11Protocol):
        _timer: asyncio.TimerHandle | None = None
        _timer_state: object = None

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            if len(self.connections) > max_connections:
                refused_log("HTTP: %d connections are open; closing new ones", max_connections)
                transport.abort()
                return
            self._watch()

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            self._watch()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self._watch()

        def connection_lost(self, exc: Exception | None) -> None:
            self._cancel()
            super().connection_lost(exc)

        def _cancel(self) -> None:
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None
                self._timer_state = None

        def _watch(self) -> None:
            """(Re)arm the timer for the state the client is in: sending a head, or a body."""
            state = self.conn.their_state
            if state is self._timer_state or self.transport.is_closing():
                return
            self._cancel()
            if state is h11.IDLE:
                self._arm(state, header_timeout_s, "request head")
            elif state is h11.SEND_BODY:
                self._arm(state, body_timeout_s + 5.0, "request body")

        def _arm(self, state: object, seconds: float, what: str) -> None:
            self._timer_state = state
            self._timer = self.loop.call_later(seconds, self._expire, state, seconds, what)

        def _expire(self, state: object, seconds: float, what: str) -> None:
            self._timer = None
            self._timer_state = None
            if self.conn.their_state is not state or self.transport.is_closing():
                self._watch()
                return
            timeout_log("HTTP: closed a connection whose %s took over %g s", what, seconds)
            self.transport.close()

    return GuardedH11Protocol


def _quiet_loop_errors(loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
    """The event loop's error handler: accept failures (EMFILE...) as rate-limited lines."""
    message = str(context.get("message", "event loop error"))
    error = context.get("exception")
    if "accept" in message or isinstance(error, OSError):
        _LOOP_LOG("HTTP: %s: %s", message, error)
        return
    loop.default_exception_handler(context)


_LOOP_LOG = _RateLimitedLog()


class HttpServer:
    """uvicorn in a background thread; `start()` returns the bound port (port 0 picks one).

    With `tls_cert` and `tls_key` (PEM files) it serves HTTPS. Connections are bounded in
    number and in the time a request head and body may take (`guarded_protocol`), and accept
    errors (out of file descriptors) are logged as rate-limited lines, not tracebacks.
    """

    def __init__(
        self,
        app: FastAPI,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        grace_s: int = 2,
        tls_cert: str | None = None,
        tls_key: str | None = None,
        header_timeout_s: float = 10.0,
        body_timeout_s: float = 30.0,
        max_connections: int = 512,
    ):
        self.host = host
        self.scheme = "http" if read_tls_files(tls_cert, tls_key) is None else "https"
        config = uvicorn.Config(
            app,
            host=host,
            port=port,
            log_level="warning",
            timeout_graceful_shutdown=grace_s,
            ssl_certfile=tls_cert,
            ssl_keyfile=tls_key,
            http=guarded_protocol(header_timeout_s, body_timeout_s, max_connections),
            backlog=min(2048, max_connections),
        )
        self.server = uvicorn.Server(config)
        self._thread: threading.Thread | None = None
        self.port = 0

    def start(self, timeout: float = 10.0) -> int:
        """Listen; returns the bound port, or raises OSError if it cannot."""
        self._thread = threading.Thread(target=self._run, name="tadpole-http", daemon=True)
        self._thread.start()
        until = time.monotonic() + timeout
        while not self.server.started:
            if not self._thread.is_alive():
                raise OSError(f"could not listen on {self.host}:{self.server.config.port}")
            if time.monotonic() > until:
                self.stop()
                raise TimeoutError(f"HTTP server not started within {timeout} s")
            time.sleep(0.01)
        self.port = int(self.server.servers[0].sockets[0].getsockname()[1])
        return self.port

    def _run(self) -> None:
        try:
            with asyncio.Runner() as runner:
                runner.get_loop().set_exception_handler(_quiet_loop_errors)
                runner.run(self.server.serve())
        except SystemExit:  # uvicorn exits when it cannot bind; start() reports it
            pass

    def stop(self, timeout: float = 5.0) -> bool:
        """Stop accepting, let in-flight requests finish (grace_s), then stop the thread.

        Waits `timeout` for that, then forces the connections closed and waits one second
        more; returns whether the server thread ended."""
        if self._thread is None:
            return True
        self.server.should_exit = True
        self._thread.join(timeout)
        if self._thread.is_alive():
            self.server.force_exit = True
            self._thread.join(1.0)
        ended = not self._thread.is_alive()
        self._thread = None
        return ended

    def __enter__(self) -> HttpServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
