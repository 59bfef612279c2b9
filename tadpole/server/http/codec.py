"""Score bodies to `ScoreJob`s and results to bodies, as JSON or msgpack; `Reject` for the
one-line HTTP refusals.

A body is decoded and validated exactly as gRPC's (`ScoringCore.parse` does the checks both
protocols share). msgpack is unpacked with size limits and no ext types; nothing is ever
unpickled. Failures of the core become HTTP codes through `tadpole.common.status.status_for`
only (`rejected`).
"""

from __future__ import annotations

import base64
import binascii
import json
import logging
from typing import TYPE_CHECKING, Any

import msgpack
from pydantic import ValidationError

from tadpole.common.status import one_line, status_for
from tadpole.server.http.schemas import (
    CONTENT_TYPE,
    JSON,
    MEDIA_TYPES,
    MSGPACK,
    Encoding,
    RewardParams,
    ScoreRequestJson,
    ScoreRequestMsgpack,
    _ScoreRequestFields,
)
from tadpole.server.requests import InvalidRequest, merge_reward_values
from tadpole.server.scorer import FrameTerms, ScoreJob

if TYPE_CHECKING:
    from tadpole.server.service import ScoringCore

log = logging.getLogger("tadpole.server.http")


class Reject(Exception):
    """An HTTP error with a one-line reason."""

    def __init__(self, status: int, detail: str, headers: dict[str, str] | None = None):
        super().__init__(detail)
        self.status = status
        self.detail = one_line(detail)
        self.headers = headers


def rejected(error: Exception) -> Reject:
    """A failure as the shared status table answers it (`tadpole.common.status`)."""
    status = status_for(error)
    if status.code == "INTERNAL":
        log.error("scoring failed", exc_info=error)
    return Reject(status.http, status.detail, status.headers or None)


def invalid(reason: str) -> Reject:
    """A body that cannot be served as sent: 422 with its reason (`status_for`'s InvalidRequest)."""
    return rejected(InvalidRequest(reason))


def media_type(value: str | None) -> str:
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
    """Body bytes -> a type-checked request, or Reject (422, `invalid`)."""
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
            raise invalid(f"body is not valid msgpack for this server: {e}") from None
        return ScoreRequestMsgpack.model_validate(obj)
    except ValidationError as e:
        raise invalid(_validation_reason(e)) from None
    except RecursionError:
        raise invalid("body is nested too deeply") from None


def to_job(body: bytes, encoding: Encoding, core: ScoringCore) -> ScoreJob:
    """Decode and validate a score body exactly as gRPC does (`ScoringCore.parse`)."""
    request = _decode_body(body, encoding, core)
    if isinstance(request, ScoreRequestJson):
        try:
            frames = base64.b64decode(request.frames, validate=True)
        except (binascii.Error, ValueError):
            raise invalid("frames: not valid base64 (standard alphabet, padded)") from None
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
        raise rejected(e) from None


def _is_q_zero(param: str) -> bool:
    name, _, value = param.partition("=")
    if name.strip().lower() != "q":
        return False
    try:
        return float(value) == 0.0
    except ValueError:
        return False


def response_encoding(accept: str | None, request_encoding: Encoding) -> Encoding:
    """The request's encoding unless Accept asks for the other one; Reject(406) if neither."""
    if not accept:
        return request_encoding
    allowed: set[str] = set()
    for item in accept.split(","):
        media, *params = (p.strip() for p in item.split(";"))
        if not any(_is_q_zero(p) for p in params):
            allowed.add(media.lower())
    if {"*/*", "application/*", CONTENT_TYPE[request_encoding]} & allowed:
        return request_encoding
    for media, encoding in MEDIA_TYPES.items():
        if media in allowed:
            return encoding
    raise Reject(406, f"Accept allows neither {JSON} nor {MSGPACK}")


def encode(terms: FrameTerms, job: ScoreJob, encoding: Encoding) -> bytes:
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
        raise Reject(
            500, "the scorer returned non-finite values, which JSON cannot carry (use msgpack)"
        ) from None
