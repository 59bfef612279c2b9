"""TD-MPC (Hansen, Wang and Su, ICML 2022), as the TADPoLe paper trains every policy with it.

The TOLD world model (`TOLD`) encodes a state into a latent `z = h(s)`, rolls it forward with
latent dynamics `z' = d(z, a)`, predicts rewards `R(z, a)`, twin values `Q(z, a)` and a policy
prior `pi(z)`. Acting is MPPI planning in latent space (`TDMPC.plan`), learning is one
gradient step on the rho-weighted consistency, reward and TD losses over an H-step sequence
from prioritised replay, then a policy step and an EMA of the target network
(`TDMPC.update`). It follows the official code (nicklashansen/tdmpc) step by step; the
docstrings say where and why it differs.

Planning is batched: `plan` takes N independent states (for example one per actor env) and
plans all of them in one computation, every tensor carrying a leading N axis. Nothing mixes
rows: elites, scores, means and stds are per row. Its random draws come either from the
agent's generator for the whole batch (the default: batched results are then statistically
equivalent to per-row planning, not the same numbers), or from one generator per row
(`generators=`): then row i draws exactly what it would draw alone, and on CPU its action and
plan are bit-identical to planning it alone, and to the official one-state loop (the tests'
`plan_single` oracle) with that generator: `RowSequential` runs each model head on each row
as the fresh, aligned (M, in) tensor it is alone (CPU GEMMs round by size and operand address,
ELU by position in its kernel), and the rest (tanh, exp, sums and topk over a row's own
elites, elementwise updates) is row-invariant (the tests check all three agree bit for bit,
over 20 seeded inputs per mode). On GPUs the heads run plain batched, which may round
differently by batch size: expect agreement to float tolerance there, and equal distributions.

Checkpoints are safetensors plus a JSON sidecar (`save_checkpoint`, `load_checkpoint`): every
piece of state is a tensor, nothing is pickled.

Why this file is long: it is one job, the TD-MPC agent (its TOLD model, MPPI planning and
update) as the official code has it in one place; split, each part would need the others'
shapes and conventions to be read.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from tadpole.learner.config import TDMPCConfig
from tadpole.learner.replay import ReplayBuffer

CHECKPOINT_FORMAT = "tadpole.tdmpc.v1"

# --- the TOLD model -------------------------------------------------------------------------


_ALIGN = 64  # bytes: what the CPU allocator gives every fresh tensor


def _fresh_like_alone(row: torch.Tensor) -> torch.Tensor:
    """`row` as a contiguous tensor at a 64-byte aligned address, as a fresh tensor is: MKL's
    small GEMMs round differently by the address of their operands (measured here: inputs
    off a 16-byte boundary change results by ulps), and row n of a batch starts wherever
    n * row size puts it."""
    if row.is_contiguous() and row.data_ptr() % _ALIGN == 0:
        return row
    return row.clone(memory_format=torch.contiguous_format)


class RowSequential(nn.Sequential):
    """nn.Sequential whose (N, M, in) inputs on CPU give row n exactly what (M, in) alone gives.

    A batched head folds (N, M, in) into (N*M, in) kernels, and CPU kernels are not row-
    invariant: GEMMs round differently by size and by operand address, and ELU's vectorised
    body and scalar tail round differently, so where a row falls in the batch (and in the
    threads' chunks) changes its bits. In planning (no autograd, CPU) this runs the whole head
    on each row as a fresh aligned (M, in) tensor, into one output tensor: the same kernels,
    shapes and addresses as the one-state loop, and as fast as the folded head at planning
    sizes (the GEMMs dominate). Training (2-D inputs), autograd and GPUs take the plain path.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        if x.dim() != 3 or x.device.type != "cpu" or torch.is_grad_enabled():
            return super().forward(x)
        out: torch.Tensor | None = None
        for n, row in enumerate(x):
            y = super().forward(_fresh_like_alone(row))
            if out is None:
                out = y.new_empty((x.shape[0], *y.shape))
            out[n] = y
        assert out is not None
        return out


def _mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """Two ELU hidden layers (the official `mlp`)."""
    return RowSequential(
        nn.Linear(in_dim, hidden), nn.ELU(), nn.Linear(hidden, hidden), nn.ELU(),
        nn.Linear(hidden, out_dim),
    )  # fmt: skip


def _q(in_dim: int, hidden: int) -> nn.Sequential:
    """A Q-function with layer normalisation and tanh on its first layer (the official `q`)."""
    return RowSequential(
        nn.Linear(in_dim, hidden), nn.LayerNorm(hidden), nn.Tanh(),
        nn.Linear(hidden, hidden), nn.ELU(), nn.Linear(hidden, 1),
    )  # fmt: skip


class TOLD(nn.Module):
    """Task-Oriented Latent Dynamics: encoder h, dynamics d, reward R, twin Q, policy pi."""

    def __init__(self, cfg: TDMPCConfig, obs_dim: int, action_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        za = cfg.latent_dim + action_dim
        self.encoder = RowSequential(
            nn.Linear(obs_dim, cfg.enc_dim), nn.ELU(), nn.Linear(cfg.enc_dim, cfg.latent_dim)
        )
        self.dynamics = _mlp(za, cfg.mlp_dim, cfg.latent_dim)
        self.reward_head = _mlp(za, cfg.mlp_dim, 1)
        self.pi_head = _mlp(cfg.latent_dim, cfg.mlp_dim, action_dim)
        self.q1, self.q2 = _q(za, cfg.mlp_dim), _q(za, cfg.mlp_dim)

    def reset_parameters(self, generator: torch.Generator) -> None:
        """Orthogonal weights, zero biases; reward and Q start at exactly 0 (official)."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.orthogonal_(m.weight, generator=generator)
                nn.init.zeros_(m.bias)
        for head in (self.reward_head, self.q1, self.q2):
            last = head[-1]
            assert isinstance(last, nn.Linear)
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)

    def track_q_grad(self, enable: bool) -> None:
        """Turn gradients of the Q-networks on or off (off for the policy step)."""
        for p in [*self.q1.parameters(), *self.q2.parameters()]:
            p.requires_grad_(enable)

    def h(self, obs: torch.Tensor) -> torch.Tensor:
        """Encode states (..., obs_dim) into latents (..., latent_dim)."""
        return self.encoder(obs)

    def next(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The next latent d(z, a) (..., latent_dim) and the reward R(z, a) (..., 1)."""
        x = torch.cat([z, a], dim=-1)
        return self.dynamics(x), self.reward_head(x)

    def pi(
        self, z: torch.Tensor, std: float = 0.0, eps: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The policy's action tanh(pi(z)); with std > 0, plus clipped Gaussian noise `std *
        eps` (eps: standard normal draws of the action's shape), kept inside (-1, 1) with a
        straight-through clamp (the official TruncatedNormal sample)."""
        mu = torch.tanh(self.pi_head(z))
        if std <= 0:
            return mu
        if eps is None:
            raise ValueError("pi with std > 0 needs its standard normal draws (eps)")
        clip = self.cfg.policy_noise_clip
        x = mu + (eps * std).clamp(-clip, clip)
        clamped = x.clamp(-1.0 + 1e-6, 1.0 - 1e-6)
        return x - x.detach() + clamped.detach()

    def Q(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Both state-action values (..., 1)."""
        x = torch.cat([z, a], dim=-1)
        return self.q1(x), self.q2(x)


# --- random draws for N planning rows -------------------------------------------------------


class _Draws:
    """Standard normal and categorical draws for N rows: one generator for the whole batch,
    or one per row (then what row i draws does not depend on the other rows)."""

    def __init__(
        self, n: int, generator: torch.Generator, per_row: Sequence[torch.Generator] | None
    ) -> None:
        if per_row is not None and len(per_row) != n:
            raise ValueError(f"{len(per_row)} generators for {n} rows")
        self.n = n
        self.generator = generator
        self.per_row = per_row

    def normal(self, shape: tuple[int, ...], device: torch.device) -> torch.Tensor:
        """(N, *shape) standard normal draws."""
        if self.per_row is None:
            return torch.randn((self.n, *shape), generator=self.generator, device=device)
        return torch.stack([torch.randn(shape, generator=g, device=device) for g in self.per_row])

    def categorical(self, probs: torch.Tensor) -> torch.Tensor:
        """(N,) indices, row i drawn from probs[i] (N, K)."""
        if self.per_row is None:
            return torch.multinomial(probs, 1, generator=self.generator).squeeze(1)
        return torch.cat(
            [torch.multinomial(p, 1, generator=g) for p, g in zip(probs, self.per_row, strict=True)]
        )


# --- the agent ------------------------------------------------------------------------------


class TDMPC:
    """TD-MPC learning and planning on one device (CPU float32 in tests).

    Differences from the official code, all deliberate:

    - `plan` plans N states at once (see the module docstring), takes the warm-start plans as
      arguments instead of keeping one `_prev_mean`, and handles a previous plan of another
      horizon (the horizon schedule can change it between two steps).
    - `plan` never returns seed-phase random actions: the caller decides (`seeding`,
      `random_actions`). Its schedules (horizon, std floor) are read at the `step` it is
      given; the official reads the std floor from the last update's step, one step behind.
    - Actions are the official rule: the first action of an elite drawn by score (softmax
      of temperature * value over the elites), plus the final std times Gaussian noise in
      training mode only (`eval_mode`: no noise). Actions are clamped to [-1, 1].
    - Importance weights multiply each sample's loss: the official `(B, 1) * (B,)` broadcast
      scales the mean loss by the batch's mean weight instead.
    - The target EMA cadence counts updates (the first update, then every `update_freq`-th),
      so it does not depend on the `step` the caller passes; the official counts step + i,
      which gives the same cadence when training starts at an even step.
    - Every random draw (initial weights, planning noise, policy noise) comes from generators
      the agent owns and checkpoints, so a resumed run makes bit-identical updates.
    """

    def __init__(
        self,
        cfg: TDMPCConfig,
        obs_dim: int,
        action_dim: int,
        *,
        device: str | torch.device = "cpu",
        seed: int = 0,
    ) -> None:
        if obs_dim < 1 or action_dim < 1:
            raise ValueError(f"obs_dim and action_dim must be >= 1, got {obs_dim}, {action_dim}")
        self.cfg = cfg
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.device = torch.device(device)
        init = torch.Generator().manual_seed(seed)  # CPU: the same weights on every device
        model = TOLD(cfg, obs_dim, action_dim)
        model.reset_parameters(init)
        self.model = model.to(self.device).eval()
        self.model_target = copy.deepcopy(self.model).requires_grad_(False)
        self.optim = torch.optim.Adam(self._model_params(), lr=cfg.lr)
        self.pi_optim = torch.optim.Adam(self.model.pi_head.parameters(), lr=cfg.lr)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed + 1)
        self.updates = 0

    def _model_params(self) -> list[nn.Parameter]:
        """Everything but the policy: the official model optimiser holds the policy too, but
        it never has a gradient there (set_to_none), so the two are the same."""
        pi = {id(p) for p in self.model.pi_head.parameters()}
        return [p for p in self.model.parameters() if id(p) not in pi]

    # --- acting -----------------------------------------------------------------------------

    def seeding(self, step: int) -> bool:
        """True while `step` is in the seed phase (uniform random training actions)."""
        return step < self.cfg.seed_steps

    def random_actions(self, n: int) -> torch.Tensor:
        """(n, A) uniform actions in [-1, 1] from the agent's generator (the seed phase)."""
        u = torch.rand((n, self.action_dim), generator=self.generator, device=self.device)
        return u * 2 - 1

    @torch.no_grad()
    def estimate_value(self, z: torch.Tensor, actions: torch.Tensor, draws: _Draws) -> torch.Tensor:
        """Discounted predicted rewards of each action sequence plus the terminal value
        min(Q1, Q2)(z_H, pi(z_H)). z (N, M, L), actions (N, H, M, A) -> (N, M)."""
        n, horizon, m, a_dim = actions.shape
        g, discount = torch.zeros((n, m, 1), device=z.device), 1.0
        for t in range(horizon):
            z, reward = self.model.next(z, actions[:, t])  # (N, M, L), (N, M, 1)
            g = g + discount * reward
            discount *= self.cfg.discount
        a = self.model.pi(z, self.cfg.min_std, draws.normal((m, a_dim), z.device))
        g = g + discount * torch.min(*self.model.Q(z, a))
        return g.squeeze(2)

    @torch.no_grad()
    def _policy_trajectories(self, z: torch.Tensor, horizon: int, draws: _Draws) -> torch.Tensor:
        """Roll the noisy policy prior out in the model: z (N, L) -> actions (N, H, P, A)."""
        n, p = z.shape[0], self.cfg.num_pi_trajs
        out = torch.empty((n, horizon, p, self.action_dim), device=z.device)
        z = z.unsqueeze(1).expand(n, p, z.shape[1])  # (N, P, L)
        for t in range(horizon):
            eps = draws.normal((p, self.action_dim), z.device)
            out[:, t] = self.model.pi(z, self.cfg.min_std, eps)
            z, _ = self.model.next(z, out[:, t])
        return out

    def _warm_start(
        self,
        n: int,
        horizon: int,
        prev_mean: torch.Tensor | None,
        has_prev: torch.Tensor | None,
    ) -> torch.Tensor:
        """The initial MPPI mean (N, H, A): zeros, or the previous plan shifted by one step
        for rows with `has_prev` (prev_mean (N, H', A); H' may differ from H)."""
        mean = torch.zeros((n, horizon, self.action_dim), device=self.device)
        if prev_mean is None:
            return mean
        if prev_mean.dim() != 3 or prev_mean.shape[0] != n or prev_mean.shape[2] != self.action_dim:
            raise ValueError(
                f"prev_mean must be ({n}, H', {self.action_dim}), got {tuple(prev_mean.shape)}"
            )
        rows = torch.ones(n, dtype=torch.bool) if has_prev is None else has_prev.to(torch.bool)
        if rows.shape != (n,):
            raise ValueError(f"has_prev must be ({n},), got {tuple(rows.shape)}")
        rows = rows.to(self.device)
        k = min(horizon, prev_mean.shape[1] - 1)
        if k > 0:
            shifted = prev_mean[:, 1 : 1 + k].to(self.device, torch.float32)  # (N, k, A)
            mean[:, :k] = torch.where(rows[:, None, None], shifted, 0.0)
        return mean

    @torch.no_grad()
    def plan(
        self,
        obs: torch.Tensor,
        *,
        step: int,
        eval_mode: bool,
        prev_mean: torch.Tensor | None = None,
        has_prev: torch.Tensor | None = None,
        generators: Sequence[torch.Generator] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """MPPI for N states at once: obs (N, obs_dim) -> actions (N, A), plan means (N, H, A).

        `step` sets the horizon and std schedules (the official passes the step count at the
        start of the episode). Rows with `has_prev` (N,) start from their previous plan
        `prev_mean` (N, H', A), shifted by one step; pass the returned means back on the next
        step of the same episode. `generators`: one per row, for per-row reproducible draws.
        """
        obs = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        if obs.dim() != 2 or obs.shape[1] != self.obs_dim or obs.shape[0] < 1:
            raise ValueError(f"obs must be (N, {self.obs_dim}), got {tuple(obs.shape)}")
        cfg = self.cfg
        n, a_dim = obs.shape[0], self.action_dim
        horizon, floor = cfg.planning_horizon(step), cfg.std_floor(step)
        s, k = cfg.num_samples, cfg.num_elites
        draws = _Draws(n, self.generator, generators)

        z = self.model.h(obs.unsqueeze(1)).squeeze(1)  # (N, 1, O) -> (N, L), row-invariant
        pi_actions = self._policy_trajectories(z, horizon, draws)  # (N, H, P, A)
        z = z.unsqueeze(1).expand(n, s + cfg.num_pi_trajs, z.shape[1])  # (N, S+P, L)
        mean = self._warm_start(n, horizon, prev_mean, has_prev)  # (N, H, A)
        std = torch.full((n, horizon, a_dim), cfg.init_std, device=self.device)

        for _ in range(cfg.iterations):
            noise = draws.normal((horizon, s, a_dim), self.device)  # (N, H, S, A)
            actions = (mean.unsqueeze(2) + std.unsqueeze(2) * noise).clamp(-1, 1)
            actions = torch.cat([actions, pi_actions], dim=2)  # (N, H, S+P, A)

            # Elites: the K best sequences of each row, weighted by exp(temperature * value).
            value = self.estimate_value(z, actions, draws).nan_to_num_(0)  # (N, S+P)
            elite_value, elite_idxs = torch.topk(value, k, dim=1)  # (N, K)
            gather = elite_idxs[:, None, :, None].expand(n, horizon, k, a_dim)
            elite_actions = torch.gather(actions, 2, gather)  # (N, H, K, A)
            score = torch.exp(cfg.temperature * (elite_value - elite_value.max(1, True)[0]))
            score = score / score.sum(1, keepdim=True)  # (N, K)

            # New mean and std: score-weighted moments of the elites, std clamped.
            w = score[:, None, :, None]  # (N, 1, K, 1)
            norm = score.sum(1)[:, None, None] + 1e-9  # (N, 1, 1)
            new_mean = (w * elite_actions).sum(2) / norm  # (N, H, A)
            var = (w * (elite_actions - new_mean.unsqueeze(2)) ** 2).sum(2) / norm
            std = var.sqrt().clamp(floor, cfg.init_std)  # (N, H, A)
            mean = cfg.momentum * mean + (1 - cfg.momentum) * new_mean

        # The official rule: the first action of an elite drawn by score; noise in training only.
        choice = draws.categorical(score)  # (N,)
        action = elite_actions[torch.arange(n, device=self.device), 0, choice]  # (N, A)
        if not eval_mode:
            action = action + std[:, 0] * draws.normal((a_dim,), self.device)
        return action.clamp(-1, 1), mean

    # --- learning ---------------------------------------------------------------------------

    def _eps(self, n: int) -> torch.Tensor:
        """(n, A) standard normal draws for the policy's noise, from the agent's generator."""
        return torch.randn((n, self.action_dim), generator=self.generator, device=self.device)

    @torch.no_grad()
    def _td_target(self, next_obs: torch.Tensor, reward: torch.Tensor) -> torch.Tensor:
        """r + gamma * min(Q1', Q2')(z', pi(z')): z' from the online encoder, Q from the target
        network, the action from the online policy with min_std noise (official). (B, 1)."""
        next_z = self.model.h(next_obs)  # (B, L)
        a = self.model.pi(next_z, self.cfg.min_std, self._eps(next_z.shape[0]))
        return reward + self.cfg.discount * torch.min(*self.model_target.Q(next_z, a))

    def _update_pi(self, zs: Sequence[torch.Tensor]) -> float:
        """One policy step: maximise rho-weighted min Q over the detached latents."""
        self.pi_optim.zero_grad(set_to_none=True)
        self.model.track_q_grad(False)
        loss = torch.zeros((), device=self.device)
        for t, z in enumerate(zs):
            a = self.model.pi(z, self.cfg.min_std, self._eps(z.shape[0]))
            q = torch.min(*self.model.Q(z, a))
            loss = loss - q.mean() * self.cfg.rho**t
        loss.backward()
        nn.utils.clip_grad_norm_(self.model.pi_head.parameters(), self.cfg.grad_clip_norm)
        self.pi_optim.step()
        self.model.track_q_grad(True)
        return float(loss.item())

    def _ema(self) -> None:
        """theta_target <- (1 - tau) theta_target + tau theta."""
        with torch.no_grad():
            for p, p_target in zip(
                self.model.parameters(), self.model_target.parameters(), strict=True
            ):
                p_target.lerp_(p, self.cfg.tau)

    def update(self, replay: ReplayBuffer, step: int) -> dict[str, float]:
        """One gradient update of TOLD on a prioritised batch of H-step sequences, then the
        policy, the replay priorities and (every update_freq updates) the target network.

        `step` is the environment step, reported in the metrics; nothing here depends on it.
        """
        cfg = self.cfg
        obs, next_obses, action, reward, idxs, weights = replay.sample(
            cfg.batch_size, cfg.horizon
        )  # (B, O), (H, B, O), (H, B, A), (H, B, 1), (B,), (B, 1)
        self.optim.zero_grad(set_to_none=True)
        self.model.train()

        z = self.model.h(obs)  # (B, L)
        zs = [z.detach()]
        consistency = reward_loss = value_loss = priority = torch.zeros(
            (obs.shape[0], 1), device=self.device
        )
        for t in range(cfg.horizon):
            q1, q2 = self.model.Q(z, action[t])  # (B, 1) each
            z, reward_pred = self.model.next(z, action[t])
            with torch.no_grad():
                next_z = self.model_target.h(next_obses[t])
                td_target = self._td_target(next_obses[t], reward[t])
            zs.append(z.detach())

            rho = cfg.rho**t
            consistency = consistency + rho * F.mse_loss(z, next_z, reduction="none").mean(
                1, keepdim=True
            )
            reward_loss = reward_loss + rho * F.mse_loss(reward_pred, reward[t], reduction="none")
            value_loss = value_loss + rho * (
                F.mse_loss(q1, td_target, reduction="none")
                + F.mse_loss(q2, td_target, reduction="none")
            )
            priority = priority + rho * (
                F.l1_loss(q1, td_target, reduction="none")
                + F.l1_loss(q2, td_target, reduction="none")
            )

        clamp = cfg.loss_clamp
        total = (
            cfg.consistency_coef * consistency.clamp(max=clamp)
            + cfg.reward_coef * reward_loss.clamp(max=clamp)
            + cfg.value_coef * value_loss.clamp(max=clamp)
        )  # (B, 1)
        weighted = (total * weights).mean()
        (weighted / cfg.horizon).backward()  # the official scales the gradient by 1/H
        grad_norm = nn.utils.clip_grad_norm_(self._model_params(), cfg.grad_clip_norm)
        self.optim.step()
        replay.update_priorities(idxs, priority.clamp(max=clamp).detach())

        pi_loss = self._update_pi(zs)
        if self.updates % cfg.update_freq == 0:
            self._ema()
        self.updates += 1
        self.model.eval()
        return {
            "consistency_loss": float(consistency.detach().mean()),
            "reward_loss": float(reward_loss.detach().mean()),
            "value_loss": float(value_loss.detach().mean()),
            "pi_loss": pi_loss,
            "total_loss": float(total.detach().mean()),
            "weighted_loss": float(weighted.detach()),
            "grad_norm": float(grad_norm),
            "step": float(step),
        }

    # --- state ------------------------------------------------------------------------------

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Model, target, both Adam states, the generator and the update counter: a flat
        dict of tensors (safetensors-ready; Adam's hyperparameters come from the config)."""
        out: dict[str, torch.Tensor] = {}
        for k, v in self.model.state_dict().items():
            out[f"model.{k}"] = v.detach().clone()
        for k, v in self.model_target.state_dict().items():
            out[f"target.{k}"] = v.detach().clone()
        for name, opt in (("optim", self.optim), ("pi_optim", self.pi_optim)):
            for i, state in opt.state_dict()["state"].items():
                for key, value in state.items():
                    out[f"{name}.{i}.{key}"] = torch.as_tensor(value).detach().clone()
        out["generator"] = self.generator.get_state()
        out["updates"] = torch.tensor(self.updates, dtype=torch.int64)
        return out

    def _check_state(self, state: dict[str, torch.Tensor]) -> None:
        """ValueError unless `state` fits this agent (keys and shapes)."""
        mine = self.state_dict()
        fixed = {k for k in mine if not k.startswith(("optim.", "pi_optim."))}
        missing = fixed - set(state)
        if missing:
            raise ValueError(f"agent state lacks {sorted(missing)[:3]} ...")
        for k in fixed - {"generator"}:
            if tuple(state[k].shape) != tuple(mine[k].shape):
                raise ValueError(
                    f"agent state {k} has shape {tuple(state[k].shape)}, this agent "
                    f"{tuple(mine[k].shape)} (another config or task?)"
                )
        extra = {k for k in set(state) - fixed if not k.startswith(("optim.", "pi_optim."))}
        if extra:
            raise ValueError(f"agent state has unknown keys {sorted(extra)[:3]}")

    def _optim_state(
        self, opt: torch.optim.Optimizer, name: str, state: dict[str, torch.Tensor]
    ) -> dict[str, Any]:
        template = opt.state_dict()
        groups = template["param_groups"]
        count = sum(len(g["params"]) for g in groups)
        per_param: dict[int, dict[str, torch.Tensor]] = {}
        for key, value in state.items():
            if key.startswith(name + "."):
                index, _, field_name = key[len(name) + 1 :].partition(".")
                if not index.isdigit() or int(index) >= count:
                    raise ValueError(f"agent state has a bad optimiser key {key}")
                per_param.setdefault(int(index), {})[field_name] = value
        return {"state": per_param, "param_groups": groups}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore what `state_dict` returned; a state that does not fit raises ValueError."""
        self._check_state(state)
        optim = self._optim_state(self.optim, "optim", state)
        pi_optim = self._optim_state(self.pi_optim, "pi_optim", state)
        n = len("model.")
        self.model.load_state_dict({k[n:]: v for k, v in state.items() if k.startswith("model.")})
        n = len("target.")
        self.model_target.load_state_dict(
            {k[n:]: v for k, v in state.items() if k.startswith("target.")}
        )
        self.optim.load_state_dict(optim)
        self.pi_optim.load_state_dict(pi_optim)
        self.generator.set_state(state["generator"].cpu())
        self.updates = int(state["updates"])

    def planner(self, generator: torch.Generator) -> TDMPC:
        """A planning copy of this agent, for acting while it learns: a frozen copy of the
        online model and `generator` for its draws. Only `plan` may be called on it;
        `update` on this agent never changes what it plans with."""
        snap = copy.copy(self)
        snap.model = copy.deepcopy(self.model).requires_grad_(False)
        snap.generator = generator
        return snap

    def policy_state_dict(self) -> dict[str, torch.Tensor]:
        """The online TOLD weights an actor needs to plan locally (no target, no optimiser)."""
        return {k: v.detach().clone() for k, v in self.model.state_dict().items()}

    def load_policy_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Load weights published by `policy_state_dict` (an actor that plans locally)."""
        self.model.load_state_dict(state)


# --- checkpoints ----------------------------------------------------------------------------


def _paths(path: str | os.PathLike[str]) -> tuple[Path, Path]:
    """`run/agent` or `run/agent.safetensors` -> (run/agent.safetensors, run/agent.json)."""
    p = Path(path)
    if p.suffix == ".safetensors":
        return p, p.with_suffix(".json")
    return Path(f"{p}.safetensors"), Path(f"{p}.json")


def _replace_atomically(path: Path, write: Any) -> None:
    """Write via a temporary file in the same folder, fsync it, then rename over `path`."""
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save_checkpoint(
    path: str | os.PathLike[str], agent: TDMPC, replay: ReplayBuffer | None = None
) -> Path:
    """Write the agent (and the replay's priorities and RNG) as `PATH.safetensors`, with the
    metadata also in `PATH.json`. Returns the safetensors path. No pickle anywhere."""
    from safetensors.torch import save_file

    tensors_path, json_path = _paths(path)
    tensors = {f"agent.{k}": v.detach().cpu().contiguous() for k, v in agent.state_dict().items()}
    meta: dict[str, Any] = {
        "format": CHECKPOINT_FORMAT,
        "config": dataclasses.asdict(agent.cfg),
        "obs_dim": agent.obs_dim,
        "action_dim": agent.action_dim,
        "updates": agent.updates,
        "replay": None,
    }
    if replay is not None:
        for k, v in replay.state_dict().items():
            tensors[f"replay.{k}"] = v.detach().cpu().contiguous()
        meta["replay"] = {
            "episodes_added": replay.episodes_added,
            "num_steps": replay.num_steps,
        }
    text = json.dumps(meta, indent=2, sort_keys=True)
    _replace_atomically(tensors_path, lambda p: save_file(tensors, str(p), {"meta": text}))
    _replace_atomically(json_path, lambda p: p.write_text(text + "\n"))
    return tensors_path


def checkpoint_info(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The checkpoint's metadata (config, dims, counters, the replay's episode count)."""
    from safetensors import safe_open

    tensors_path, _ = _paths(path)
    with safe_open(str(tensors_path), framework="pt") as f:
        meta = (f.metadata() or {}).get("meta")
    if meta is None:
        raise ValueError(f"{tensors_path} is not a TD-MPC checkpoint (no metadata)")
    info: dict[str, Any] = json.loads(meta)
    if info.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{tensors_path}: unknown checkpoint format {info.get('format')!r}")
    return info


def load_checkpoint(
    path: str | os.PathLike[str], agent: TDMPC, replay: ReplayBuffer | None = None
) -> dict[str, Any]:
    """Restore `agent` (and `replay`, which must already hold the checkpoint's episodes,
    re-added in the same order) from `save_checkpoint`'s files. Returns the metadata.
    A checkpoint that does not fit raises ValueError before anything is changed."""
    from safetensors.torch import load_file

    info = checkpoint_info(path)
    if (info["obs_dim"], info["action_dim"]) != (agent.obs_dim, agent.action_dim):
        raise ValueError(
            f"checkpoint is for obs_dim {info['obs_dim']}, action_dim {info['action_dim']}; "
            f"the agent has {agent.obs_dim}, {agent.action_dim}"
        )
    tensors = load_file(str(_paths(path)[0]))  # CPU; the loaders move to the devices
    agent_state = {k[6:]: v for k, v in tensors.items() if k.startswith("agent.")}
    replay_state = {k[7:]: v for k, v in tensors.items() if k.startswith("replay.")}
    agent._check_state(agent_state)
    if replay is not None:
        if not replay_state:
            raise ValueError("the checkpoint holds no replay state")
        replay.load_state_dict(replay_state)
    agent.load_state_dict(agent_state)
    return info
