"""The HTTP bodies as pydantic models (they are the OpenAPI schemas too), and the limits
the schemas state.

Field names are those of `protos/reward.proto`'s `ScoreRequest`; the models are strict (no
coercion, no unknown keys), so a body that validates is the body gRPC would have received.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from tadpole.common.serve_config import ServeConfig
from tadpole.server.requests import MAX_WEIGHT
from tadpole.server.reward import VARIANTS

Encoding = Literal["json", "msgpack"]

JSON = "application/json"
MSGPACK = "application/msgpack"
MEDIA_TYPES: dict[str, Encoding] = {
    JSON: "json",
    MSGPACK: "msgpack",
    "application/x-msgpack": "msgpack",
    "application/vnd.msgpack": "msgpack",
}
CONTENT_TYPE: dict[Encoding, str] = {"json": JSON, "msgpack": MSGPACK}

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
    normalization: str | None = None

    def values(self) -> dict[str, Any]:
        nr = self.noise_range
        return {
            "noise_range": None if nr is None else (nr.low, nr.high),
            "w_align": self.w_align,
            "w_rec": self.w_rec,
            "noise_samples": self.noise_samples,
            "variant": self.variant or None,
            "negative_prompt": self.negative_prompt or None,
            "normalization": self.normalization or None,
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


# --- OpenAPI ------------------------------------------------------------------------------

ERRORS: dict[int | str, dict[str, Any]] = {
    406: {"model": Error, "description": "Accept allows neither JSON nor msgpack"},
    408: {"model": Error, "description": "The body did not arrive in time"},
    413: {"model": Error, "description": "Body larger than limits.max_message_bytes"},
    415: {"model": Error, "description": "Content-Type is neither JSON nor msgpack"},
    422: {"model": Error, "description": "Invalid request, with the one-line reason"},
    429: {
        "model": Error,
        "description": "The batcher's queue is full, every HTTP scoring slot is taken "
        "(--http-max-inflight), or the server holds too many request bytes; back off and "
        "retry (Retry-After)",
    },
    431: {"model": Error, "description": "The request head is over 16 KiB"},
    499: {"model": Error, "description": "The client went away before its answer"},
    503: {"model": Error, "description": "The model is still loading (or the server stopping)"},
    504: {"model": Error, "description": "The deadline passed before the frames were scored"},
}

SCORE_BODY = {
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
