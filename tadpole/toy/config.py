"""The toy domain's command configs, light to import (no torch): `tadpole` builds its flags.

`train-toy-model DIR` (`tadpole.toy.train`) and `eval-reward` (`tadpole.toy.evaluate`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

SWEEP_LEVELS = (100, 200, 300, 400, 500, 600, 700, 800, 900)
"""Noise levels of eval-reward's sweep."""


@dataclass(frozen=True)
class TrainToyConfig:
    """`tadpole train-toy-model DIR`: train the toy cartpole diffusion model into DIR."""

    dir: str = field(
        metadata={
            "help": "output model folder (DiffusionScorer loads it)",
            "positional": True,
            "metavar": "DIR",
        },
    )
    task: str = field(
        default="cartpole-swingup", metadata={"help": "cartpole task whose frames are rendered"}
    )
    minutes: float = field(
        default=20.0,
        metadata={"help": "wall-time cap on the optimisation, minutes (0: no cap, needs --steps)"},
    )
    steps: int = field(default=0, metadata={"help": "optimiser steps (0: until --minutes)"})
    seed: int = field(default=0, metadata={"help": "seed of the data, the weights and the noise"})
    frames: int = field(default=16384, metadata={"help": "training frames (random states)"})
    batch_size: int = field(default=32, metadata={"help": "frames per optimiser step"})
    lr: float = field(default=5e-4, metadata={"help": "AdamW learning rate after warm-up"})
    warmup_steps: int = field(default=100, metadata={"help": "linear learning-rate warm-up"})
    weight_decay: float = field(default=0.01, metadata={"help": "AdamW weight decay"})
    caption_dropout: float = field(
        default=0.15, metadata={"help": "share of frames trained with the empty caption"}
    )
    snr_gamma: float = field(default=5.0, metadata={"help": "loss weight min(SNR, gamma)"})
    ema_decay: float = field(default=0.999, metadata={"help": "EMA decay of the saved weights"})
    latent_scale: float = field(
        default=1.0, metadata={"help": "scaling factor of the background-subtracted pixels"}
    )
    eval_every: int = field(
        default=100, metadata={"help": "probe the held-out AUC every N steps (0: only at the end)"}
    )
    eval_frames: int = field(
        default=64, metadata={"help": "held-out frames for the probe, half upright, half hanging"}
    )
    threads: int = field(default=0, metadata={"help": "torch CPU threads (0: torch's default)"})

    def __post_init__(self) -> None:
        if not self.dir:
            raise ValueError("the output folder DIR is required")
        if self.minutes <= 0 and self.steps <= 0:
            raise ValueError("give --steps, --minutes or both: the run needs an end")
        if not 0.0 <= self.caption_dropout < 1.0:
            raise ValueError(f"caption_dropout must be in [0, 1), got {self.caption_dropout}")
        if self.frames < self.batch_size or self.batch_size < 1:
            raise ValueError(
                f"need frames >= batch_size >= 1, got {self.frames}, {self.batch_size}"
            )
        if self.eval_frames < 2:
            raise ValueError(f"eval_frames must be at least 2, got {self.eval_frames}")


@dataclass(frozen=True)
class EvalRewardConfig:
    """`tadpole eval-reward`: a semantic report of the reward variants on held-out frames."""

    model: str = field(
        default="tadpole/models/toy-cartpole", metadata={"help": "the toy model folder to evaluate"}
    )
    out: str = field(default="eval-reward", metadata={"help": "folder for eval.json, sweep.png"})
    task: str = field(default="cartpole-swingup", metadata={"help": "cartpole task"})
    frames: int = field(
        default=384,
        metadata={"help": "held-out frames: a third upright, a third hanging, a third any pose"},
    )
    seed: int = field(default=20_261_212, metadata={"help": "seed of held-out states and noise"})
    noise_range: tuple[int, int] = field(
        default=(400, 500), metadata={"help": "noise-level range [low, high) of the class stats"}
    )
    sweep_frames: int = field(
        default=48, metadata={"help": "frames per class at each noise level of the sweep"}
    )
    policy_steps: int = field(
        default=250, metadata={"help": "agent steps per scripted-policy episode (0: no ranking)"}
    )
    device: str = field(default="cpu", metadata={"help": "device of the scorer"})
    dtype: Literal["float32", "bfloat16"] = field(
        default="float32", metadata={"help": "scorer dtype (bfloat16: faster on recent CPUs)"}
    )
    batch: int = field(default=64, metadata={"help": "frames per scorer call"})
    threads: int = field(default=0, metadata={"help": "torch CPU threads (0: torch's default)"})

    def __post_init__(self) -> None:
        if self.frames < 6:
            raise ValueError(f"frames must be at least 6 (two per group), got {self.frames}")
        if self.sweep_frames < 2 or self.batch < 1 or self.policy_steps < 0:
            raise ValueError("sweep_frames must be >= 2, batch >= 1 and policy_steps >= 0")
