"""TD-MPC hyperparameters (a frozen dataclass, the presets, the schedules) and LearnConfig.

The defaults are the official TD-MPC defaults (nicklashansen/tdmpc, `cfgs/default.yaml`), which
the TADPoLe paper uses unchanged (its Table A3); the presets add the per-task lines of the
paper's table. `cpu-small` is ours, not the paper's: a cut-down model and planner for tests and
CPU demos. Light on purpose (no torch import), so the CLI can build its parser cheaply.

Steps are agent steps (one action = one step, whatever the action repeat), as in the official
code, where `step` counts environment transitions stored in the replay buffer.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from tadpole.common.defaults import RunNormalization
from tadpole.config import apply_overrides


def linear_schedule(start: float, end: float, duration: int, step: int) -> float:
    """`start` at step 0, moving linearly to `end` at `duration` steps, then `end`."""
    mix = min(max(step / duration, 0.0), 1.0) if duration > 0 else 1.0
    return (1.0 - mix) * start + mix * end


@dataclass(frozen=True)
class TDMPCConfig:
    """TD-MPC: the TOLD world model, MPPI planning and the learning rule (official defaults)."""

    # --- environment and loop ---------------------------------------------------------------
    discount: float = field(default=0.99, metadata={"help": "discount factor gamma"})
    seed_steps: int = field(
        default=5000,
        metadata={
            "help": "agent steps of uniform random actions before planning and updates start "
            "(the official loop then does seed_steps updates at once: one per step so far)"
        },
    )
    train_steps: int = field(
        default=2_000_000,
        metadata={
            "help": "agent steps to train for (the paper: 2M; Meta-World 700k): the learner "
            "makes no updates past it; `tadpole run` runs this long unless --steps says"
        },
    )
    updates_per_step: float = field(
        default=1.0,
        metadata={"help": "gradient updates per environment step received (official: 1)"},
    )
    eval_freq: int = field(
        default=10_000,
        metadata={
            "help": "an evaluation round every this many env steps (official; Meta-World 20k): "
            "the learner asks actors for eval_episodes evaluation episodes"
        },
    )
    eval_episodes: int = field(
        default=10,
        metadata={
            "help": "episodes per evaluation round, whose success rate goes to eval.csv "
            "(official 10; Meta-World 30); also the runner's final evaluation"
        },
    )
    # --- replay -----------------------------------------------------------------------------
    max_buffer_size: int = field(
        default=1_000_000,
        metadata={
            "help": "replay capacity in transitions; the oldest episodes go when it is full "
            "(the paper: unlimited; the official buffer holds train_steps)"
        },
    )
    per_alpha: float = field(
        default=0.6, metadata={"help": "prioritised replay: sampling prob ~ priority^alpha"}
    )
    per_beta: float = field(
        default=0.4, metadata={"help": "prioritised replay: importance weight (N P)^-beta"}
    )
    per_eps: float = field(
        default=1e-6, metadata={"help": "added to every updated priority (official)"}
    )
    # --- planning (MPPI) --------------------------------------------------------------------
    horizon: int = field(
        default=5, metadata={"help": "planning and training horizon H (after the schedule)"}
    )
    horizon_start: float = field(
        default=1.0, metadata={"help": "planning horizon schedule: start value"}
    )
    horizon_schedule_steps: int = field(
        default=25_000,
        metadata={"help": "planning horizon schedule: steps from horizon_start to horizon"},
    )
    iterations: int = field(
        default=6, metadata={"help": "MPPI iterations (paper: 12 humanoid, 8 dog, 6 default)"}
    )
    num_samples: int = field(
        default=512, metadata={"help": "action sequences sampled per iteration (population)"}
    )
    num_elites: int = field(
        default=64, metadata={"help": "best sequences that set the next mean and std"}
    )
    mixture_coef: float = field(
        default=0.05,
        metadata={"help": "policy trajectories, as a fraction of num_samples (5%)"},
    )
    momentum: float = field(
        default=0.1,
        metadata={"help": "weight of the previous mean in each MPPI mean update (official)"},
    )
    temperature: float = field(
        default=0.5, metadata={"help": "MPPI score = exp(temperature * (value - max value))"}
    )
    init_std: float = field(
        default=2.0,
        metadata={"help": "initial sampling std of each plan, also its upper clamp (official)"},
    )
    std_start: float = field(
        default=0.5, metadata={"help": "exploration schedule: lower std clamp at step 0"}
    )
    min_std: float = field(
        default=0.05,
        metadata={
            "help": "exploration schedule end value; also the policy's noise std in planning "
            "and in the TD targets"
        },
    )
    std_schedule_steps: int = field(
        default=25_000,
        metadata={"help": "exploration schedule: steps from std_start to min_std"},
    )
    policy_noise_clip: float = field(
        default=0.3,
        metadata={"help": "clip of the policy's Gaussian noise before truncation (official)"},
    )
    # --- architecture -----------------------------------------------------------------------
    enc_dim: int = field(default=256, metadata={"help": "hidden width of the state encoder"})
    mlp_dim: int = field(
        default=512, metadata={"help": "hidden width of dynamics, reward, Q and policy MLPs"}
    )
    latent_dim: int = field(
        default=50, metadata={"help": "latent state size (paper: 100 humanoid and dog)"}
    )
    # --- learning ---------------------------------------------------------------------------
    lr: float = field(default=1e-3, metadata={"help": "Adam learning rate (paper: 1e-3, dog 3e-4)"})
    batch_size: int = field(
        default=512, metadata={"help": "sequences per gradient update (paper: 512, dog 2048)"}
    )
    rho: float = field(
        default=0.5, metadata={"help": "temporal weight rho^t of the losses over the horizon"}
    )
    consistency_coef: float = field(
        default=2.0, metadata={"help": "weight of the latent consistency loss (c3)"}
    )
    reward_coef: float = field(default=0.5, metadata={"help": "weight of the reward loss (c1)"})
    value_coef: float = field(default=0.1, metadata={"help": "weight of the value loss (c2)"})
    loss_clamp: float = field(
        default=1e4, metadata={"help": "per-sample clamp of each loss term (official)"}
    )
    tau: float = field(
        default=0.01, metadata={"help": "target network EMA rate (zeta = 1 - tau = 0.99)"}
    )
    update_freq: int = field(
        default=2, metadata={"help": "update the target network every this many updates"}
    )
    grad_clip_norm: float = field(
        default=10.0, metadata={"help": "clip of the gradient norm (model and policy)"}
    )

    def __post_init__(self) -> None:
        """Refuse settings that cannot work, with a one-line reason."""
        positive = (
            "seed_steps",
            "horizon",
            "iterations",
            "num_samples",
            "num_elites",
            "enc_dim",
            "mlp_dim",
            "latent_dim",
            "batch_size",
            "update_freq",
            "max_buffer_size",
            "train_steps",
            "eval_freq",
            "eval_episodes",
        )
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.num_elites > self.num_samples:
            raise ValueError(
                f"num_elites ({self.num_elites}) must not exceed num_samples ({self.num_samples})"
            )
        if not 0 < self.discount <= 1:
            raise ValueError(f"discount must be in (0, 1], got {self.discount}")
        if not 0 <= self.mixture_coef < 1 or not 0 <= self.momentum < 1:
            raise ValueError("mixture_coef and momentum must be in [0, 1)")
        if not 0 < self.tau <= 1:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if self.per_alpha < 0 or self.per_beta < 0 or self.per_eps <= 0:
            raise ValueError("per_alpha and per_beta must be >= 0 and per_eps > 0")
        if not 1 <= self.horizon_start <= self.horizon:
            raise ValueError(f"horizon_start must be in [1, horizon], got {self.horizon_start}")
        if not 0 < self.min_std <= self.init_std or not 0 < self.std_start <= self.init_std:
            raise ValueError("min_std and std_start must be in (0, init_std]")
        for name in ("lr", "temperature", "grad_clip_norm", "loss_clamp", "policy_noise_clip"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.updates_per_step < 0 or self.rho <= 0:
            raise ValueError("updates_per_step must be >= 0 and rho > 0")

    @property
    def num_pi_trajs(self) -> int:
        """Policy trajectories added to each MPPI population (official: int(0.05 * 512) = 25)."""
        return int(self.mixture_coef * self.num_samples)

    def planning_horizon(self, step: int) -> int:
        """The planning horizon at `step`: horizon_start -> horizon, rounded down (official)."""
        scheduled = linear_schedule(
            self.horizon_start, self.horizon, self.horizon_schedule_steps, step
        )
        return int(min(self.horizon, scheduled))

    def std_floor(self, step: int) -> float:
        """The lower clamp of the MPPI std at `step`: std_start -> min_std (exploration)."""
        return linear_schedule(self.std_start, self.min_std, self.std_schedule_steps, step)


DEFAULT = TDMPCConfig()

#: The paper's Table A3 (= the official task configs), plus our small CPU preset.
PRESETS: dict[str, TDMPCConfig] = {
    "default": DEFAULT,
    "humanoid": dataclasses.replace(DEFAULT, iterations=12, latent_dim=100, lr=1e-3),
    "dog": dataclasses.replace(DEFAULT, iterations=8, latent_dim=100, lr=3e-4, batch_size=2048),
    # The paper: 700k steps; success rate over 30 evaluation episodes every 20k env steps.
    "metaworld": dataclasses.replace(
        DEFAULT, train_steps=700_000, eval_freq=20_000, eval_episodes=30
    ),
    # Not the paper's: for tests and CPU demos on small tasks. About 30 ms of one CPU core
    # per update and per plan at cartpole sizes (5 states, 1 action) on the dev machine.
    "cpu-small": dataclasses.replace(
        DEFAULT,
        seed_steps=1000,
        train_steps=2000,
        eval_freq=1000,
        eval_episodes=1,
        horizon_schedule_steps=5000,
        std_schedule_steps=5000,
        iterations=4,
        num_samples=256,
        num_elites=32,
        enc_dim=64,
        mlp_dim=128,
        latent_dim=50,
        batch_size=128,
        max_buffer_size=200_000,
    ),
}


def preset_for(task: str) -> TDMPCConfig:
    """The paper's preset for a task name: humanoid-*, dog-*, mw-*, else the default."""
    if not task:
        raise ValueError("task must not be empty")
    domain = task.split("-", 1)[0]
    if domain in ("humanoid", "dog"):
        return PRESETS[domain]
    if domain == "mw":
        return PRESETS["metaworld"]
    return PRESETS["default"]


@dataclass(frozen=True)
class LearnConfig:
    """`tadpole learn`: the TD-MPC learner serving LearnerService."""

    task: str = field(
        default="cartpole-swingup", metadata={"help": "task name (tadpole.actor.envs.list_tasks)"}
    )
    prompt: str | None = field(
        default=None, metadata={"help": "the text prompt (recorded; actors send the rewards)"}
    )
    run_dir: str = field(
        default="runs/learner",
        metadata={"help": "run folder: episode log, checkpoints, metrics; resumed if present"},
    )
    host: str = field(default="127.0.0.1", metadata={"help": "address to listen on"})
    port: int = field(default=50061, metadata={"help": "gRPC port (0 picks a free one)"})
    port_file: str | None = field(
        default=None, metadata={"help": "write the bound port to this file once listening"}
    )
    preset: str | None = field(
        default=None,
        metadata={"help": f"TD-MPC preset ({', '.join(PRESETS)}); unset: by task"},
    )
    set: list[str] = field(
        default_factory=list,
        metadata={"help": "TD-MPC overrides as KEY=VALUE, e.g. seed_steps=1000 batch_size=256"},
    )
    device: str = field(default="cpu", metadata={"help": "torch device for model and planning"})
    threads: int = field(
        default=0,
        metadata={
            "help": "torch CPU threads, intra- and inter-op (0: OMP_NUM_THREADS if set, as "
            "`tadpole run` sets it, else the cores available)"
        },
    )
    seed: int = field(default=0, metadata={"help": "seed of the model, replay and planner"})
    max_act_batch: int = field(
        default=64, metadata={"help": "states planned together in one MPPI call"}
    )
    act_delay_ms: float = field(
        default=2.0, metadata={"help": "Act batching wait, from the first queued request"}
    )
    checkpoint_every: int = field(
        default=5000, metadata={"help": "write a checkpoint every this many env steps"}
    )
    reward_norm: RunNormalization = field(
        default="none",
        metadata={
            "help": "rescale each training episode's text reward with running statistics of "
            "the run (saved with checkpoints): minmax into [-1, 1], standardize to mean 0 std "
            "1; the paper's empirical normalisations, meant for a server asked for "
            "normalization 'direct' (none: the rewards as the actors sent them)"
        },
    )
    train: bool = field(default=True, metadata={"help": "do gradient updates (off: serve only)"})
    fsync: bool = field(default=True, metadata={"help": "fsync the episode log before acks"})
    tensorboard: bool = field(default=True, metadata={"help": "write TensorBoard events"})
    exit_when_trained: bool = field(
        default=False,
        metadata={
            "help": "a bounded job: once train_steps env steps are in and their updates done, "
            "write the final checkpoint and plot.png and exit with code 0 (off: serve until "
            "stopped)"
        },
    )
    max_message_mb: float = field(default=64.0, metadata={"help": "largest gRPC message, MiB"})
    episode_steps: int | None = field(
        default=None,
        metadata={
            "help": "agent steps per episode as the actors run them (their action repeat and "
            "--max-steps), for the log and replay sizing; unset: the task's default"
        },
    )
    token: str | None = field(
        default=None,
        metadata={
            "help": "shared bearer token that LearnerService calls need (health stays open); "
            "default: $TADPOLE_TOKEN"
        },
    )
    insecure_no_token: bool = field(
        default=False,
        metadata={
            "help": "allow listening beyond loopback without a token (anyone who reaches the "
            "port can drive the learner); also TADPOLE_ALLOW_NO_TOKEN=1"
        },
    )
    tls_cert: str | None = field(
        default=None, metadata={"help": "PEM certificate chain: serve over TLS (with --tls-key)"}
    )
    tls_key: str | None = field(default=None, metadata={"help": "PEM private key for --tls-cert"})
    log_level: str = field(default="WARNING", metadata={"help": "Python logging level"})

    def tdmpc(self) -> TDMPCConfig:
        """The preset for the task (or the named one) with the KEY=VALUE overrides applied."""
        base = PRESETS[self.preset] if self.preset else preset_for(self.task)
        return apply_overrides(base, self.set, "TD-MPC")
