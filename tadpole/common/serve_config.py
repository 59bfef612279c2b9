"""`tadpole serve` settings: the image and video reward server's one frozen config.

Light on purpose (no torch, diffusers, MuJoCo or gymnasium import), so the CLI builds its
parser on a core install. The server modules re-export these names.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

from tadpole.common.defaults import (
    CLIP_MODEL,
    DEFAULT_NORMALIZATION,
    IMAGE_MODEL,
    MOTION_ADAPTER,
    NOISE_RANGE_IMAGE,
    NOISE_RANGE_VIDEO,
    UNCOND_PROMPT_VIDEO,
    VIDEO_BASE_MODEL,
    W_ALIGN,
    W_REC,
    TermNormalization,
)

if TYPE_CHECKING:
    from tadpole.server.requests import Defaults, Limits


@dataclass(frozen=True)
class ServeConfig:
    """`tadpole serve`: the reward server (images; video windows with --video-scorer).

    One config for both services: the batching wait, the mock's latency and the reward
    defaults serve images and video alike, except the noise range, whose paper default
    differs (`noise_range` for images, `video_noise_range` for video windows).
    """

    scorer: Literal["mock", "diffusion", "clip"] = field(
        default="mock",
        metadata={"help": "mock (no model, for tests), diffusion, or clip (VLM-RM's CLIP reward)"},
    )
    model: str = field(
        default=IMAGE_MODEL,
        metadata={"help": "diffusers folder or Hub id in the local HF cache (diffusion scorer)"},
    )
    clip_model: str = field(
        default=CLIP_MODEL,
        metadata={"help": "transformers CLIP folder or Hub id in the local HF cache (clip scorer)"},
    )
    clip_baseline: str = field(
        default="",
        metadata={
            "help": "clip scorer: VLM-RM's baseline prompt, the scene without the goal (a "
            "contrastive request's negative prompt replaces it)"
        },
    )
    clip_alpha: float = field(
        default=0.5, metadata={"help": "clip scorer: VLM-RM's alpha in [0, 1] (0: plain CLIP)"}
    )
    host: str = field(default="127.0.0.1", metadata={"help": "address to listen on"})
    port: int = field(default=50051, metadata={"help": "gRPC port (0 picks a free one)"})
    http_port: int | None = field(
        default=None,
        metadata={"help": "also serve HTTP (FastAPI) on this port; 0 picks one; unset: off"},
    )
    metrics_port: int | None = field(
        default=None,
        metadata={
            "help": "serve Prometheus /metrics (both protocols, video included) on this port "
            "of --host; 0 picks one; unset: on the HTTP port if --http-port is set, else off"
        },
    )
    port_file: str | None = field(
        default=None, metadata={"help": "write the bound port to this file once listening"}
    )
    max_batch: int = field(
        default=32, metadata={"help": "noise draws (frames x noise_samples) per model call"}
    )
    max_delay_ms: float = field(
        default=5.0,
        metadata={
            "help": "batching wait, counted from the first queued request (image and video "
            "batchers)"
        },
    )
    idle_ms: float | None = field(
        default=None,
        metadata={
            "help": "also close a batch once no request arrived for this long (off if unset)"
        },
    )
    settle_ms: float | None = field(
        default=20.0,
        metadata={
            "help": "after a model call, keep the next batch open up to this long, so the "
            "clients just answered can join it; it closes as soon as every client of the "
            "last two batches is in, so a lone client never waits (0: off)"
        },
    )
    max_queue: int = field(
        default=1024, metadata={"help": "queued requests before RESOURCE_EXHAUSTED"}
    )
    mock_latency_ms: float = field(
        default=0.0,
        metadata={"help": "mock scorers (image and video): simulated model time per batch"},
    )
    device: str = field(default="auto", metadata={"help": "auto, cpu, cuda, cuda:1, ..."})
    dtype: Literal["auto", "float32", "float16", "bfloat16"] = field(
        default="auto", metadata={"help": "auto: float16 on GPU, float32 on CPU"}
    )
    weights_variant: Literal["auto", "default", "fp16"] = field(
        default="auto",
        metadata={
            "help": "model weight files: auto (plain, else an fp16-only snapshot's "
            "*.fp16.safetensors, upcast to --dtype), default or fp16"
        },
    )
    batch_invariant: Literal["auto", "on", "off"] = field(
        default="auto",
        metadata={
            "help": "diffusion scorers: give every batch-sensitive op the bits of fixed-shape "
            "pieces, so a frame's reward does not depend on its batch company (auto: on on "
            "CPU, where it cost 0.7-1.1x s/frame in float32 and 0.9-1.1x in bfloat16 on the "
            "real-width model; off on GPU)"
        },
    )
    noise_range: tuple[int, int] = field(
        default=NOISE_RANGE_IMAGE,
        metadata={"help": "default noise-level range [low, high) of images (video: below)"},
    )
    w_align: float = field(
        default=W_ALIGN, metadata={"help": "default alignment weight (w1), images and video"}
    )
    w_rec: float = field(
        default=W_REC, metadata={"help": "default reconstruction weight (w2), images and video"}
    )
    noise_samples: int = field(
        default=1, metadata={"help": "default noise draws averaged per frame"}
    )
    variant: Literal["paper", "rec", "contrastive"] | None = field(
        default=None,
        metadata={
            "help": "default reward variant: paper (the paper's weighted sum), rec "
            "(symlog(w_rec*rec)), contrastive (symlog(w_rec*(rec-rec_negative)); requests "
            "must then send a negative_prompt, or the server has --negative-prompt). Unset: "
            "the model's own, contrastive against 'a pole hanging down' for the shipped "
            "toy-cartpole (its paper variant carries little signal), else paper"
        },
    )
    negative_prompt: str | None = field(
        default=None,
        metadata={"help": "default negative prompt for contrastive requests that send none"},
    )
    normalization: TermNormalization = field(
        default=DEFAULT_NORMALIZATION,
        metadata={
            "help": "default reward normalisation f in f(w1*align) + f(w2*rec): symlog (the "
            "paper's), direct (none) or symexp; requests may name their own"
        },
    )
    max_request_frames: int = field(default=256, metadata={"help": "frames per request"})
    max_frame_side: int = field(default=2048, metadata={"help": "pixels per frame side"})
    max_message_mb: float = field(default=64.0, metadata={"help": "largest gRPC message, MiB"})
    threads: int = field(default=64, metadata={"help": "gRPC worker threads"})
    reserve_threads: int = field(
        default=8,
        metadata={
            "help": "worker threads kept free for health and GetInfo: scoring calls and video "
            "streams past threads - reserve_threads are refused at once (RESOURCE_EXHAUSTED)"
        },
    )
    max_inflight_mb: float = field(
        default=256.0,
        metadata={"help": "request bytes held by scoring, both protocols, MiB; more: refused"},
    )
    http_header_timeout_s: float = field(
        default=10.0,
        metadata={"help": "HTTP: close a connection whose request head is not in by then"},
    )
    http_body_timeout_s: float = field(
        default=30.0, metadata={"help": "HTTP: answer 408 to a body not fully read by then"}
    )
    http_max_connections: int = field(
        default=512,
        metadata={
            "help": "HTTP: open connections; past it a new one closes the one waiting longest "
            "for a request head (else itself)"
        },
    )
    http_max_inflight: int = field(
        default=64,
        metadata={"help": "HTTP: scoring requests in progress; more are refused at once (429)"},
    )
    insecure_no_token: bool = field(
        default=False,
        metadata={
            "help": "allow listening beyond loopback without a token (anyone who reaches the "
            "port can score); also TADPOLE_ALLOW_NO_TOKEN=1"
        },
    )
    warmup: bool = field(default=True, metadata={"help": "score a dummy batch before SERVING"})
    token: str | None = field(
        default=None,
        repr=False,
        metadata={
            "help": "shared bearer token that scoring needs on both protocols (health stays "
            "open); unset: read TADPOLE_TOKEN, which unlike a flag does not show in ps"
        },
    )
    tls_cert: str | None = field(
        default=None, metadata={"help": "PEM certificate chain: serve gRPC and HTTP over TLS"}
    )
    tls_key: str | None = field(default=None, metadata={"help": "PEM private key for --tls-cert"})
    # --- the video reward service (Video-TADPoLe), with --video-scorer ---
    video_scorer: Literal["off", "mock", "diffusion"] = field(
        default="off", metadata={"help": "video scorer: off, mock (no model) or diffusion"}
    )
    video_model: str = field(
        default=VIDEO_BASE_MODEL,
        metadata={"help": "AnimateDiff pipeline folder, or SD 1.5-class base folder / Hub id"},
    )
    video_motion_adapter: str | None = field(
        default=None,
        metadata={"help": f"MotionAdapter folder or Hub id for a base model ({MOTION_ADAPTER})"},
    )
    video_uncond_prompt: str = field(
        default=UNCOND_PROMPT_VIDEO, metadata={"help": "unconditional (negative) prompt"}
    )
    video_max_sessions: int = field(
        default=32, metadata={"help": "concurrent video sessions (streams) before refusing"}
    )
    video_idle_timeout_s: float = field(
        default=60.0, metadata={"help": "drop a session after this long without a message"}
    )
    video_start_timeout_s: float = field(
        default=5.0, metadata={"help": "refuse a stream whose start message is not in by then"}
    )
    video_max_window: int = field(default=16, metadata={"help": "largest window size n"})
    video_max_episode_frames: int = field(
        default=10_000, metadata={"help": "frames per streamed episode"}
    )
    video_max_clip_frames: int = field(default=256, metadata={"help": "frames per ScoreClip"})
    video_max_batch_frames: int = field(
        default=64, metadata={"help": "window frames (windows x n) per UNet call"}
    )
    video_encode_batch: int = field(default=32, metadata={"help": "frames per VAE call"})
    video_noise_range: tuple[int, int] = field(
        default=NOISE_RANGE_VIDEO,
        metadata={
            "help": "default noise-level range [low, high) of video windows (--noise-range "
            "is the images')"
        },
    )

    @property
    def limits(self) -> Limits:
        from tadpole.server.requests import Limits

        return Limits(
            max_request_frames=self.max_request_frames, max_frame_side=self.max_frame_side
        )

    def __post_init__(self) -> None:
        if self.variant is None:  # the model's own default (tadpole.models.default_variant)
            from tadpole.models import default_variant

            variant, negative = default_variant(self.model if self.scorer == "diffusion" else None)
            object.__setattr__(self, "variant", variant)
            if self.negative_prompt is None:
                object.__setattr__(self, "negative_prompt", negative)

    @property
    def defaults(self) -> Defaults:
        from tadpole.server.requests import Defaults

        assert self.variant is not None  # __post_init__ gave it the model's own
        return Defaults(
            noise_range=self.noise_range,
            w_align=self.w_align,
            w_rec=self.w_rec,
            noise_samples=self.noise_samples,
            variant=self.variant,
            negative_prompt=self.negative_prompt,
            normalization=self.normalization,
        )

    @property
    def video_defaults(self) -> Defaults:
        """What a video start or clip gets for the reward parameters it leaves unset: the
        image defaults, with the video noise range."""
        from dataclasses import replace

        return replace(self.defaults, noise_range=self.video_noise_range)

    @property
    def max_message_bytes(self) -> int:
        return int(self.max_message_mb * 1024 * 1024)


def batch_invariant_setting(value: str) -> bool | None:
    """`--batch-invariant` as the scorers take it: None (auto: by device), True or False."""
    return {"auto": None, "on": True, "off": False}[value]
