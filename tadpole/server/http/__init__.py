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
`tadpole.common.auth` for why). `HttpServer` serves HTTPS given a certificate and key.

Nothing on this endpoint is ever unpickled; msgpack is unpacked with size limits and no ext
types.

The package, one job a module: `schemas` (the bodies and the OpenAPI limits), `codec` (bodies
to jobs and back), `routes` (`create_app`), `guard` (the bounds on connections, request bytes
and requests in progress) and `server` (`HttpServer`).
"""

from tadpole.server.http.guard import MAX_HEAD_BYTES, guarded_protocol
from tadpole.server.http.routes import create_app
from tadpole.server.http.schemas import (
    Error,
    Health,
    Info,
    NoiseRange,
    RewardParams,
    ScoreRequestJson,
    ScoreRequestMsgpack,
    ScoreResponse,
    state_limits,
)
from tadpole.server.http.server import HttpServer
from tadpole.server.metrics import Metrics

__all__ = [
    "MAX_HEAD_BYTES",
    "Error",
    "Health",
    "HttpServer",
    "Info",
    "Metrics",
    "NoiseRange",
    "RewardParams",
    "ScoreRequestJson",
    "ScoreRequestMsgpack",
    "ScoreResponse",
    "create_app",
    "guarded_protocol",
    "state_limits",
]
