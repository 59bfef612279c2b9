"""`POST /v1/explain`: the gRPC `Explain` method over HTTP (`tadpole.server.explain`).

The body is reward.proto's `ExplainRequest` in proto3 JSON (field names as in the .proto or
their lowerCamelCase forms, bytes as base64); the answer is `ExplainResponse` in proto3 JSON
(images base64: (R, R, 3) uint8 RGB, the difference map (R, R) float32 little-endian). It
reads its body under the same byte budget and size limit as `/v1/score`, takes an HTTP
scoring slot, validates with the same `plan_explain` and queues on the same batcher. A scorer
that cannot explain (clip) is 422 with the reason (gRPC: FAILED_PRECONDITION).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from fastapi import FastAPI, Request
from fastapi.responses import Response
from google.protobuf import json_format
from starlette.concurrency import run_in_threadpool

from tadpole.protos import reward_pb2
from tadpole.server.http.codec import JSON, Reject, media_type, rejected
from tadpole.server.http.guard import HttpAdmission, await_result
from tadpole.server.http.lifecycle import (
    Served,
    TimeoutHeader,
    TimeoutQuery,
    deadline_of,
    remaining,
    serve_frames,
)
from tadpole.server.http.schemas import ERRORS
from tadpole.server.metrics import Metrics

if TYPE_CHECKING:
    from tadpole.server.service import ScoringCore

EXPLAIN_BODY = {
    "requestBody": {
        "required": True,
        "description": "reward.proto's ExplainRequest as proto3 JSON: prompt, frames (base64 "
        "of N*H*W*3 uint8 RGB bytes), shape (N, H, W, 3), seeds, noise_levels, params. At most "
        "16 frames x noise levels.",
        "content": {JSON: {"schema": {"type": "object"}}},
    },
    "responses": {
        "200": {
            "description": "ExplainResponse as proto3 JSON: per frame and noise level the "
            "noised frame, the denoised predictions with and without the prompt (base64 of "
            "R*R*3 uint8) and their difference map (base64 of R*R float32, little-endian).",
            "content": {JSON: {"schema": {"type": "object"}}},
        }
    },
}


def _decode(body: bytes) -> reward_pb2.ExplainRequest:
    try:
        return json_format.Parse(body, reward_pb2.ExplainRequest())
    except (json_format.ParseError, UnicodeDecodeError, RecursionError) as e:
        raise Reject(422, f"body is not an ExplainRequest in proto3 JSON: {e}") from None


def explain_route(
    app: FastAPI,
    current: Callable[[], ScoringCore | None],
    admission: HttpAdmission,
    metrics: Metrics,
    guard: list[Any],
    unauthorized: dict[int | str, Any],
) -> None:
    """Add `POST /v1/explain` to the app (the token guard and slots as `/v1/score`)."""
    from tadpole.server.explain import explain_call, explain_response

    @app.post(
        "/v1/explain",
        responses={**ERRORS, **unauthorized},
        openapi_extra=EXPLAIN_BODY,
        summary="Explain frames: the denoised predictions the reward compares",
        dependencies=guard,
    )
    async def explain(
        request: Request,
        timeout_s: TimeoutQuery = None,
        x_timeout_seconds: TimeoutHeader = None,
    ) -> Response:
        """Per frame and noise level: noised frame, cond and uncond predictions, difference."""
        deadline = deadline_of(time.monotonic(), timeout_s, x_timeout_seconds)

        def prepare(request: Request) -> None:
            if media_type(request.headers.get("content-type")) != JSON:
                raise Reject(415, f"Content-Type must be {JSON}")

        async def work(c: ScoringCore, body: bytes, _: None) -> Served:
            message = await run_in_threadpool(_decode, body)
            left = remaining(deadline)
            try:
                plan, future = explain_call(c, message, deadline)
            except Exception as e:  # InvalidRequest, Unsupported, QueueFull, BatcherClosed
                raise rejected(e) from None
            terms = await await_result(request, future, left)  # type: ignore[arg-type]
            answer = explain_response(c, plan, terms)  # type: ignore[arg-type]
            content = json_format.MessageToJson(
                answer, preserving_proto_field_name=True, indent=None
            )
            return Served(content, JSON, plan.job.n)

        return await serve_frames(
            request,
            kind="http-explain",
            current=current,
            admission=admission,
            metrics=metrics,
            deadline=deadline,
            prepare=prepare,
            work=work,
        )
