"""`tadpole actor` settings: one frozen dataclass, each field's help is its `--help` line.

Light on purpose (no MuJoCo, torch or gRPC import), so the CLI can build its parser cheaply.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

NO_LEARNER = "none"
"""`--learner none`: uniform random actions chosen locally; episodes go to `--output`."""


@dataclass(frozen=True)
class ActorConfig:
    """`tadpole actor`: steps K environments in lockstep, scores their frames on the reward
    server, asks the learner for actions, and ships complete episodes to the learner."""

    env: str = field(
        default="humanoid-stand", metadata={"help": "task name, e.g. humanoid-stand, mw-door-open"}
    )
    prompt: str | None = field(
        default=None,
        metadata={"help": "text prompt (unset: the learner's prompt, else the task's default)"},
    )
    reward_server: str = field(
        default="127.0.0.1:50051",
        metadata={"help": "reward server HOST:PORT (a comma list of IP:PORT is balanced)"},
    )
    learner: str = field(
        default="127.0.0.1:50052",
        metadata={
            "help": "learner HOST:PORT, or 'none': random actions chosen locally and episodes "
            "written to --output (data collection, trying the actor without a learner)"
        },
    )
    output: str | None = field(
        default=None,
        metadata={"help": "with --learner none: append episodes here (as learner log records)"},
    )
    num_envs: int = field(default=1, metadata={"help": "environments stepped in lockstep (K)"})
    seed: int = field(default=0, metadata={"help": "seed of the envs, actions and reward noise"})
    actor_id: str = field(
        default="actor-0",
        metadata={"help": "stable id of this actor; (actor id, episode) names an episode"},
    )
    first_episode: int = field(
        default=0,
        metadata={
            "help": "number of the first episode; a restarted actor that keeps its id must "
            "start past the episodes it already shipped (the learner drops repeats)"
        },
    )
    render_size: int | None = field(
        default=None, metadata={"help": "frame side in pixels (unset: the task's paper size)"}
    )
    render_quality: Literal["paper", "fast"] = field(
        default="paper",
        metadata={"help": "paper, or fast: no multisampling, shadows or reflections (CPU)"},
    )
    cameras: str | None = field(
        default=None,
        metadata={
            "help": "comma list of camera names or ids scored per step; the text reward is "
            "their mean (unset: the task's reward camera)"
        },
    )
    action_repeat: int | None = field(
        default=None, metadata={"help": "simulator steps per agent step (unset: the task's)"}
    )
    noise_level: Literal["episode", "frame"] = field(
        default="episode",
        metadata={
            "help": "episode: one noise level t per episode, fresh source noise per frame (the "
            "authors' draw); frame: t drawn per frame from the frame's seed (per window with "
            "--video)"
        },
    )
    sky: str | None = field(
        default=None,
        metadata={
            "help": "skybox PNG (4 x 3 cube faces) for the Humanoid and Dog scenes, e.g. the "
            "authors' custom_envs/common_assets/skybox.png (unset or empty: the procedural sky)"
        },
    )
    noise_range: tuple[int, int] | None = field(
        default=None,
        metadata={"help": "noise-level range LOW HIGH of t (unset: the task's, [400, 500))"},
    )
    max_steps: int | None = field(
        default=None,
        metadata={"help": "cut episodes after this many agent steps (unset: the task's length)"},
    )
    episodes: int | None = field(
        default=None, metadata={"help": "stop after this many complete episodes (unset: never)"}
    )
    eval_only: bool = field(
        default=False,
        metadata={"help": "run only evaluation episodes (deterministic actions, videos saved)"},
    )
    eval_every: int | None = field(
        default=None,
        metadata={
            "help": "also run every Nth round of episodes as an evaluation round (besides the "
            "learner's requests; unset: only when the learner asks)"
        },
    )
    eval_dir: str | None = field(
        default="eval",
        metadata={"help": "folder for evaluation videos (env 0, first camera); '': no videos"},
    )
    video_fps: int | None = field(
        default=None, metadata={"help": "frames/s of evaluation videos (unset: the task's)"}
    )
    explain_videos: bool = field(
        default=False,
        metadata={
            "help": "also write EVAL_DIR/explained/ videos: each eval frame with its `tadpole "
            "explain` strip beside it, at the episode's noise level t (one Explain request "
            "per frame to the reward server)"
        },
    )
    max_backlog: int = field(
        default=8,
        metadata={
            "help": "complete episodes kept until the learner acknowledges them; a new round "
            "of episodes waits (the actor pauses) while the next one would not fit"
        },
    )
    reward_timeout_s: float = field(
        default=30.0, metadata={"help": "deadline of one reward request, seconds"}
    )
    learner_timeout_s: float = field(
        default=30.0, metadata={"help": "deadline of one learner request, seconds"}
    )
    backoff_initial_s: float = field(
        default=0.1, metadata={"help": "first wait before retrying a failed request, seconds"}
    )
    backoff_max_s: float = field(
        default=5.0, metadata={"help": "longest wait between retries, seconds (jittered)"}
    )
    flush_timeout_s: float = field(
        default=10.0,
        metadata={"help": "on shutdown, how long to wait for unacknowledged episodes, seconds"},
    )
    log_every_s: float = field(
        default=5.0, metadata={"help": "seconds between progress lines (0: no progress lines)"}
    )
    reward_token: str | None = field(
        default=None,
        metadata={"help": "bearer token for the reward server (unset: $TADPOLE_TOKEN)"},
    )
    learner_token: str | None = field(
        default=None,
        metadata={"help": "bearer token for the learner (unset: $TADPOLE_TOKEN)"},
    )
    reward_tls: str | None = field(
        default=None,
        metadata={
            "help": "TLS to the reward server: a CA file (PEM) to verify it with, or 'system' "
            "for the system roots (unset: plaintext)"
        },
    )
    learner_tls: str | None = field(
        default=None,
        metadata={"help": "TLS to the learner: a CA file (PEM), or 'system' (unset: plaintext)"},
    )
    video: bool = field(
        default=False,
        metadata={
            "help": "Video-TADPoLe: stream each env's frames to a video session (each frame "
            "sent once); an episode ships once all its rewards are final (needs a server "
            "with --video-scorer)"
        },
    )
    video_window: int | None = field(
        default=None,
        metadata={"help": "with --video: frames per scored window n (unset: the task's n, else 4)"},
    )
    video_stride: int | None = field(
        default=None,
        metadata={"help": "with --video: frames between windows (unset: the task's, else 1)"},
    )
    video_alignment: Literal["reset", "step"] = field(
        default="reset",
        metadata={
            "help": "with --video: reset (the authors' windows, from the reset frame o_0) or "
            "step (windows from the frame after step 0)"
        },
    )

    def __post_init__(self) -> None:
        """Refuse settings that cannot work, with a one-line reason (no MuJoCo needed)."""
        positive = {"num_envs": self.num_envs, "max_backlog": self.max_backlog}
        for name, value in positive.items():
            if value < 1:
                raise ValueError(f"{name} must be at least 1, got {value}")
        for name in ("render_size", "action_repeat", "max_steps", "episodes", "eval_every"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name} must be at least 1 when set, got {value}")
        if self.video_fps is not None and self.video_fps < 1:
            raise ValueError(f"video_fps must be at least 1 when set, got {self.video_fps}")
        if self.max_backlog < self.num_envs:
            raise ValueError(
                f"max_backlog ({self.max_backlog}) must hold one round of episodes "
                f"(num_envs = {self.num_envs})"
            )
        if self.first_episode < 0:
            raise ValueError(f"first_episode must be >= 0, got {self.first_episode}")
        if not any(a.strip() for a in self.reward_server.split(",")):
            raise ValueError("reward_server must give at least one HOST:PORT")
        if not self.learner:
            raise ValueError("learner must be HOST:PORT or 'none'")
        if not self.actor_id:
            raise ValueError("actor_id must not be empty")
        if self.prompt is not None and not self.prompt.strip():
            raise ValueError("prompt must not be empty when set")
        for name in ("reward_timeout_s", "learner_timeout_s", "backoff_initial_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.backoff_max_s < self.backoff_initial_s:
            raise ValueError("backoff_max_s must be at least backoff_initial_s")
        if self.flush_timeout_s < 0 or self.log_every_s < 0:
            raise ValueError("flush_timeout_s and log_every_s must be >= 0")
        if self.output is not None and self.learner != NO_LEARNER:
            raise ValueError("--output is for --learner none; a learner stores the episodes")
        for name in ("video_window", "video_stride"):
            value = getattr(self, name)
            if value is not None and not self.video:
                raise ValueError(f"{name} is for --video")
            if value is not None and value < 1:
                raise ValueError(f"{name} must be at least 1 when set, got {value}")
        window, stride = self.video_windowing()
        if self.video and stride > window:
            raise ValueError(f"video_stride ({stride}) must be at most video_window ({window})")
        if self.explain_videos and (self.video or not self.eval_dir):
            raise ValueError(
                "explain_videos needs eval videos of image rewards: an eval_dir and no --video"
            )
        if self.noise_level not in ("episode", "frame"):
            raise ValueError(f"noise_level must be 'episode' or 'frame', got {self.noise_level!r}")
        if self.noise_range is not None and not 0 <= self.noise_range[0] < self.noise_range[1]:
            raise ValueError(f"noise_range must satisfy 0 <= LOW < HIGH, got {self.noise_range}")
        if self.camera_list == ():
            raise ValueError(f"cameras must name at least one camera, got {self.cameras!r}")

    @property
    def local(self) -> bool:
        """True with `--learner none`: no learner process, random actions chosen here."""
        return self.learner == NO_LEARNER

    @property
    def camera_list(self) -> tuple[int | str, ...] | None:
        """`cameras` parsed: names stay strings, integers become camera ids; None if unset."""
        if self.cameras is None:
            return None
        parts = [p.strip() for p in self.cameras.split(",") if p.strip()]
        return tuple(int(p) if p.lstrip("-").isdigit() else p for p in parts)

    def video_windowing(self) -> tuple[int, int]:
        """(n, stride) of the video windows: the flags, else the paper's for the task."""
        from tadpole.common.tasks import DEFAULT_VIDEO_WINDOW, video_task

        task = video_task(self.env)
        window = self.video_window or (task.window if task else DEFAULT_VIDEO_WINDOW)
        stride = self.video_stride or (task.stride if task else 1)
        return window, min(stride, window) if self.video_stride is None else stride
