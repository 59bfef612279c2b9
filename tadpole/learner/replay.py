"""Episode replay with prioritised sampling of H-step sequences, as TD-MPC trains on.

Like the official buffer, transitions are stored one slot per agent step in flat tensors on
the buffer's device (`obs`, `next_obs`, `action`, `reward`), with one priority per slot. A
sequence of H steps may start at a slot only if the episode has H steps left from there, so a
sequence never crosses an episode boundary. Episodes may differ in length.

Where this differs from the official buffer, and why:

- Episodes of any length (the official buffer assumes one fixed `episode_length`), and a start
  is valid when H steps remain (the official one masks the last H starts, one more than needed).
- A fixed capacity used as a ring of whole episodes: when a new episode does not fit, the
  oldest episodes are evicted (the official buffer never fills: it holds all training steps).
  Storage grows on demand up to the capacity, so a 1M-step buffer costs nothing up front.
- Sampling is with replacement (`torch.multinomial`), so each draw picks slot i with
  probability exactly p_i^alpha / sum p^alpha and the importance weights (N P(i))^-beta
  (normalised by the batch's largest) are the right ones; the official draws without
  replacement, which is the same when the buffer is much larger than a batch.
- All randomness comes from the buffer's own `torch.Generator`, saved in `state_dict()`.

Not thread-safe: the caller serialises `add_episode`, `sample` and `update_priorities` (the
learner holds one lock around the agent and its buffer).
"""

from __future__ import annotations

import numpy as np
import torch

from tadpole.learner.config import TDMPCConfig

_MAX_CATEGORIES = 2**24  # torch.multinomial's limit on the number of slots
_FIRST_ALLOCATION = 4096  # slots allocated at first (grown by doubling up to the capacity)

ArrayLike = np.ndarray | torch.Tensor


class ReplayBuffer:
    """TD-MPC's prioritised episode replay (PER alpha, beta from the config)."""

    def __init__(
        self,
        cfg: TDMPCConfig,
        obs_dim: int,
        action_dim: int,
        episode_length: int | None = None,
        device: str | torch.device = "cpu",
        seed: int = 0,
    ) -> None:
        """`episode_length` (agent steps) is a sizing hint only: any length is accepted."""
        if obs_dim < 1 or action_dim < 1:
            raise ValueError(f"obs_dim and action_dim must be >= 1, got {obs_dim}, {action_dim}")
        if cfg.max_buffer_size > _MAX_CATEGORIES:
            raise ValueError(f"max_buffer_size must be <= {_MAX_CATEGORIES}")
        self.cfg = cfg
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.device = torch.device(device)
        self.capacity = cfg.max_buffer_size
        first = max(_FIRST_ALLOCATION, 4 * (episode_length or 0))
        self._allocate(min(self.capacity, first))
        self._ptr = 0  # next free slot
        self._num_steps = 0
        self._live: dict[int, tuple[int, int]] = {}  # episode number -> (start slot, length)
        self.episodes_added = 0  # episodes ever added, evicted ones included
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed)

    # --- storage ----------------------------------------------------------------------------

    def _allocate(self, size: int) -> None:
        """(Re)allocate every slot tensor with `size` slots, keeping what is stored."""
        old = getattr(self, "_obs", None)
        kept = 0 if old is None else old.shape[0]

        def grow(t: torch.Tensor | None, shape: tuple[int, ...], dtype: torch.dtype):
            new = torch.zeros((size, *shape), dtype=dtype, device=self.device)
            if t is not None:
                new[:kept] = t
            return new

        f32 = torch.float32
        self._obs = grow(old, (self.obs_dim,), f32)  # (C, obs_dim)
        self._next_obs = grow(getattr(self, "_next_obs", None), (self.obs_dim,), f32)
        self._action = grow(getattr(self, "_action", None), (self.action_dim,), f32)
        self._reward = grow(getattr(self, "_reward", None), (), f32)  # (C,)
        self._priority = grow(getattr(self, "_priority", None), (), f32)  # (C,); 0: empty
        # Steps left in the slot's episode from that slot on (0: empty slot).
        self._remaining = grow(getattr(self, "_remaining", None), (), torch.int64)
        self._episode = grow(getattr(self, "_episode", None), (), torch.int64)  # (C,)
        if old is None:
            self._episode.fill_(-1)
        else:
            self._episode[kept:] = -1

    @property
    def num_steps(self) -> int:
        """Transitions held now (evicted episodes not counted)."""
        return self._num_steps

    @property
    def num_episodes(self) -> int:
        """Episodes held now."""
        return len(self._live)

    def _evict(self, episode: int) -> None:
        start, length = self._live.pop(episode)
        self._num_steps -= length
        end = start + length
        self._priority[start:end] = 0
        self._remaining[start:end] = 0
        self._episode[start:end] = -1

    def _place(self, length: int) -> int:
        """Pick the first slot of a new episode, evicting what it would overwrite."""
        if length > self.capacity:
            raise ValueError(
                f"an episode of {length} steps does not fit a buffer of {self.capacity}"
            )
        start = self._ptr
        if start + length > self.capacity:  # wrap: whatever is left past here is the oldest
            tail = self._episode[start:].unique().tolist()
            for episode in tail:
                if episode >= 0:
                    self._evict(episode)
            start = 0
        end = start + length
        if end > self._obs.shape[0]:
            size = self._obs.shape[0]
            while size < end:
                size *= 2
            self._allocate(min(size, self.capacity))
        for episode in self._episode[start:end].unique().tolist():
            if episode >= 0:
                self._evict(episode)
        return start

    def add_episode(self, obs: ArrayLike, action: ArrayLike, reward: ArrayLike) -> None:
        """Store one episode: obs (T+1, obs_dim), action (T, action_dim), reward (T,).

        Its slots get the largest priority in the buffer (1 when it is empty), as the
        official buffer does, so new data is sampled soon. Bad input raises ValueError and
        changes nothing.
        """
        o = torch.as_tensor(obs, dtype=torch.float32)
        a = torch.as_tensor(action, dtype=torch.float32)
        r = torch.as_tensor(reward, dtype=torch.float32)
        self._check_episode(o, a, r)
        length = a.shape[0]
        start = self._place(length)
        end = start + length
        max_priority = float(self._priority.max()) if self._live else 1.0
        if max_priority <= 0:
            max_priority = 1.0
        self._obs[start:end] = o[:-1].to(self.device)
        self._next_obs[start:end] = o[1:].to(self.device)
        self._action[start:end] = a.to(self.device)
        self._reward[start:end] = r.to(self.device)
        self._priority[start:end] = max_priority
        self._remaining[start:end] = torch.arange(length, 0, -1, device=self.device)
        self._episode[start:end] = self.episodes_added
        self._live[self.episodes_added] = (start, length)
        self._num_steps += length
        self.episodes_added += 1
        self._ptr = end

    def _check_episode(self, o: torch.Tensor, a: torch.Tensor, r: torch.Tensor) -> None:
        if a.dim() != 2 or a.shape[1] != self.action_dim or a.shape[0] < 1:
            raise ValueError(
                f"action must be (T, {self.action_dim}) with T >= 1, got {tuple(a.shape)}"
            )
        steps = a.shape[0]
        if o.shape != (steps + 1, self.obs_dim):
            raise ValueError(f"obs must be ({steps + 1}, {self.obs_dim}), got {tuple(o.shape)}")
        if r.shape != (steps,):
            raise ValueError(f"reward must be ({steps},), got {tuple(r.shape)}")
        for name, t in (("obs", o), ("action", a), ("reward", r)):
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name} holds NaN or infinite values")
        if bool((a.abs() > 1.0 + 1e-6).any()):
            raise ValueError("actions must lie in [-1, 1]")

    # --- sampling ---------------------------------------------------------------------------

    def sample(
        self, batch_size: int, horizon: int
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Draw `batch_size` H-step sequences by priority.

        Returns obs (B, obs_dim), next_obses (H, B, obs_dim), action (H, B, A),
        reward (H, B, 1), idxs (B,) int64 start slots, weights (B, 1) importance weights.
        """
        if batch_size < 1 or horizon < 1:
            raise ValueError(f"batch_size and horizon must be >= 1, got {batch_size}, {horizon}")
        probs = self.probabilities(horizon)
        if probs is None:
            raise ValueError(f"no episode with {horizon} steps in the buffer yet")
        idxs = torch.multinomial(probs, batch_size, replacement=True, generator=self.generator)
        count = int((probs > 0).sum())  # N: the valid starts
        weights = (count * probs[idxs]) ** (-self.cfg.per_beta)  # (B,)
        weights = (weights / weights.max()).unsqueeze(1)  # (B, 1)
        steps = idxs.unsqueeze(0) + torch.arange(horizon, device=self.device).unsqueeze(1)
        return (
            self._obs[idxs],  # (B, obs_dim)
            self._next_obs[steps],  # (H, B, obs_dim)
            self._action[steps],  # (H, B, A)
            self._reward[steps].unsqueeze(2),  # (H, B, 1)
            idxs,
            weights,
        )

    def probabilities(self, horizon: int) -> torch.Tensor | None:
        """P(start slot) over the allocated slots: priority^alpha on valid starts, else 0."""
        valid = self._remaining >= horizon
        if not bool(valid.any()):
            return None
        # the mask after the exponent: with alpha = 0, 0 ** 0 = 1 would make invalid starts likely
        probs = torch.where(valid, self._priority**self.cfg.per_alpha, 0.0)
        total = probs.sum()
        if not bool(total > 0):  # every valid priority zero (alpha > 0): uniform
            probs = valid.to(torch.float32)
            total = probs.sum()
        return probs / total

    def update_priorities(self, idxs: torch.Tensor, priorities: torch.Tensor) -> None:
        """Set the priorities of sampled start slots (the official adds per_eps)."""
        idxs = idxs.to(self.device).reshape(-1)
        values = priorities.detach().to(self.device, torch.float32).reshape(-1)
        if idxs.shape != values.shape:
            raise ValueError(f"{idxs.numel()} slots but {values.numel()} priorities")
        if not bool(torch.isfinite(values).all()) or bool((values < 0).any()):
            raise ValueError("priorities must be finite and >= 0")
        live = self._remaining[idxs] > 0
        if not bool(live.all()):
            raise ValueError("priority update for an empty or evicted slot")
        self._priority[idxs] = values + self.cfg.per_eps

    # --- checkpoints ------------------------------------------------------------------------

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Priorities, RNG state and counters (tensors only). The episodes themselves are not
        in it: re-add them in the same order, then `load_state_dict`."""
        return {
            "priority": self._priority.detach().cpu().clone(),
            "generator": self.generator.get_state(),
            "episodes_added": torch.tensor(self.episodes_added, dtype=torch.int64),
            "num_steps": torch.tensor(self.num_steps, dtype=torch.int64),
            "ptr": torch.tensor(self._ptr, dtype=torch.int64),
        }

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore priorities and RNG onto a buffer holding the same episodes, re-added in
        the same order; a buffer that does not match raises ValueError and is unchanged."""
        expected = {"priority", "generator", "episodes_added", "num_steps", "ptr"}
        if set(state) != expected:
            raise ValueError(f"replay state needs keys {sorted(expected)}, got {sorted(state)}")
        mine = (self.episodes_added, self.num_steps, self._ptr)
        theirs = tuple(int(state[k]) for k in ("episodes_added", "num_steps", "ptr"))
        if mine != theirs:
            raise ValueError(
                f"the checkpoint's replay held (episodes added, steps, next slot) {theirs}, "
                f"this buffer {mine}: re-add exactly the checkpoint's episodes first"
            )
        n = self._priority.shape[0]
        priority = state["priority"].to(self.device, torch.float32)
        if priority.dim() != 1:
            raise ValueError(f"bad priority tensor of shape {tuple(priority.shape)}")
        if priority.shape[0] > n:
            if bool((priority[n:] != 0).any()):
                raise ValueError("the checkpoint's priorities do not fit this buffer's slots")
            priority = priority[:n]
        restored = torch.zeros_like(self._priority)
        restored[: priority.shape[0]] = priority
        if not torch.equal(restored > 0, self._remaining > 0):
            raise ValueError("the checkpoint's priorities do not match this buffer's episodes")
        self.generator.set_state(state["generator"].cpu())
        self._priority = restored
