"""TD-MPC: config and presets, prioritised replay, the TOLD heads, MPPI planning (batched
against per-row and against the official one-state loop), updates, and checkpoint/resume.

CPU float32 and a tiny config throughout, so the file runs in seconds.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from torch import nn

from tadpole.config import parse
from tadpole.learner.config import PRESETS, TDMPCConfig, linear_schedule, preset_for
from tadpole.learner.replay import ReplayBuffer
from tadpole.learner.tdmpc import (
    TDMPC,
    TOLD,
    checkpoint_info,
    load_checkpoint,
    save_checkpoint,
)

OBS, ACT = 6, 2
TINY = dataclasses.replace(
    PRESETS["cpu-small"],
    seed_steps=10,
    num_samples=64,
    num_elites=8,
    iterations=3,
    mlp_dim=32,
    enc_dim=32,
    latent_dim=8,
    batch_size=16,
    max_buffer_size=10_000,
)
LATE = 10**6  # a step past every schedule: horizon 5, std floor min_std


@torch.no_grad()
def plan_single(
    agent: TDMPC,
    obs: torch.Tensor,
    *,
    step: int,
    eval_mode: bool,
    prev_mean: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The official one-state MPPI loop: obs (obs_dim,) -> action (A,), mean (H, A).

    The test oracle for `agent.plan` (same rule, same draws in the same order, so `plan` on
    one row with the same generator state gives the same result). `prev_mean` (H', A): the
    previous plan (None: t0).
    """
    cfg, a_dim = agent.cfg, agent.action_dim
    gen = generator if generator is not None else agent.generator
    obs = torch.as_tensor(obs, dtype=torch.float32, device=agent.device).reshape(1, -1)
    if obs.shape[1] != agent.obs_dim:
        raise ValueError(f"obs must have {agent.obs_dim} values, got {obs.shape[1]}")
    horizon, floor = cfg.planning_horizon(step), cfg.std_floor(step)
    s, k, p = cfg.num_samples, cfg.num_elites, cfg.num_pi_trajs

    # Policy trajectories
    pi_actions = torch.empty((horizon, p, a_dim), device=agent.device)
    z = agent.model.h(obs).repeat(p, 1)  # (P, L)
    for t in range(horizon):
        eps = torch.randn((p, a_dim), generator=gen, device=agent.device)
        pi_actions[t] = agent.model.pi(z, cfg.min_std, eps)
        z, _ = agent.model.next(z, pi_actions[t])

    # Initial state and parameters
    z = agent.model.h(obs).repeat(s + p, 1)  # (S+P, L)
    mean = torch.zeros((horizon, a_dim), device=agent.device)
    std = torch.full((horizon, a_dim), cfg.init_std, device=agent.device)
    if prev_mean is not None:
        keep = min(horizon, prev_mean.shape[0] - 1)
        mean[:keep] = prev_mean[1 : 1 + keep]

    for _ in range(cfg.iterations):
        noise = torch.randn((horizon, s, a_dim), generator=gen, device=agent.device)
        actions = (mean.unsqueeze(1) + std.unsqueeze(1) * noise).clamp(-1, 1)
        actions = torch.cat([actions, pi_actions], dim=1)  # (H, S+P, A)

        g, discount, zt = torch.zeros((s + p, 1), device=agent.device), 1.0, z
        for t in range(horizon):
            zt, reward = agent.model.next(zt, actions[t])
            g = g + discount * reward
            discount *= cfg.discount
        eps = torch.randn((s + p, a_dim), generator=gen, device=agent.device)
        g = g + discount * torch.min(*agent.model.Q(zt, agent.model.pi(zt, cfg.min_std, eps)))
        value = g.nan_to_num_(0).squeeze(1)  # (S+P,)

        elite_value, elite_idxs = torch.topk(value, k)
        elite_actions = actions[:, elite_idxs]  # (H, K, A)
        score = torch.exp(cfg.temperature * (elite_value - elite_value.max()))
        score = score / score.sum()
        norm = score.sum() + 1e-9
        new_mean = (score[None, :, None] * elite_actions).sum(1) / norm  # (H, A)
        var = (score[None, :, None] * (elite_actions - new_mean.unsqueeze(1)) ** 2).sum(1)
        std = (var / norm).sqrt().clamp(floor, cfg.init_std)
        mean = cfg.momentum * mean + (1 - cfg.momentum) * new_mean

    choice = torch.multinomial(score, 1, generator=gen)
    action = elite_actions[0, choice[0]]
    if not eval_mode:
        action = action + std[0] * torch.randn((a_dim,), generator=gen, device=agent.device)
    return action.clamp(-1, 1), mean


def _episode(rng: np.random.Generator, steps: int, tag: float = 0.0):
    """A random episode: obs (T+1, OBS) with obs[:, 0] = tag and obs[:, 1] = t."""
    obs = rng.standard_normal((steps + 1, OBS)).astype(np.float32)
    obs[:, 0] = tag
    obs[:, 1] = np.arange(steps + 1)
    action = rng.uniform(-1, 1, (steps, ACT)).astype(np.float32)
    reward = rng.standard_normal(steps).astype(np.float32)
    return obs, action, reward


def _filled(cfg: TDMPCConfig = TINY, episodes: int = 4, steps: int = 30, seed: int = 0):
    replay = ReplayBuffer(cfg, OBS, ACT, episode_length=steps, seed=seed)
    rng = np.random.default_rng(seed)
    for e in range(episodes):
        replay.add_episode(*_episode(rng, steps, tag=e))
    return replay


def _agent(cfg: TDMPCConfig = TINY, seed: int = 0, scramble: bool = True) -> TDMPC:
    """An agent whose reward and Q heads are not zero (the official init zeroes them)."""
    agent = TDMPC(cfg, OBS, ACT, seed=seed)
    if scramble:
        g = torch.Generator().manual_seed(seed + 100)
        with torch.no_grad():
            for p in agent.model.parameters():
                p.add_(0.3 * torch.randn(p.shape, generator=g))
    return agent


# --- config ---------------------------------------------------------------------------------


def test_presets_match_the_papers_table():
    d, hum, dog, mw = (PRESETS[k] for k in ("default", "humanoid", "dog", "metaworld"))
    assert (d.discount, d.seed_steps, d.per_alpha, d.per_beta) == (0.99, 5000, 0.6, 0.4)
    assert (d.horizon, d.num_samples, d.num_elites, d.num_pi_trajs) == (5, 512, 64, 25)
    assert (d.momentum, d.temperature, d.min_std, d.init_std) == (0.1, 0.5, 0.05, 2.0)
    assert (d.mlp_dim, d.enc_dim, d.rho, d.tau, d.update_freq) == (512, 256, 0.5, 0.01, 2)
    assert (d.reward_coef, d.value_coef, d.consistency_coef) == (0.5, 0.1, 2.0)
    assert (d.grad_clip_norm, d.updates_per_step, d.max_buffer_size) == (10, 1, 1_000_000)
    assert (d.iterations, d.latent_dim, d.lr, d.batch_size) == (6, 50, 1e-3, 512)
    assert (hum.iterations, hum.latent_dim, hum.lr, hum.batch_size) == (12, 100, 1e-3, 512)
    assert (dog.iterations, dog.latent_dim, dog.lr, dog.batch_size) == (8, 100, 3e-4, 2048)
    assert (mw.iterations, mw.latent_dim, mw.train_steps) == (6, 50, 700_000)
    assert (mw.eval_freq, mw.eval_episodes) == (20_000, 30)  # success rate over 30 every 20k
    assert (d.eval_freq, d.eval_episodes, d.train_steps) == (10_000, 10, 2_000_000)
    assert preset_for("humanoid-walk") == hum and preset_for("dog-run") == dog
    assert preset_for("mw-door-open") == mw and preset_for("cartpole-swingup") == d
    assert PRESETS["cpu-small"].num_samples < d.num_samples


def test_every_field_documents_itself_and_becomes_a_flag():
    for f in dataclasses.fields(TDMPCConfig):
        assert f.metadata.get("help"), f.name
    cfg = parse(TDMPCConfig, ["--iterations", "12", "--lr", "3e-4"], prog="tdmpc")
    assert (cfg.iterations, cfg.lr, cfg.horizon) == (12, 3e-4, 5)


def test_schedules_at_given_steps():
    cfg = PRESETS["default"]
    assert [cfg.planning_horizon(s) for s in (0, 6249, 6250, 12500, 18750, 25000, 10**7)] == [
        1, 1, 2, 3, 4, 5, 5,
    ]  # fmt: skip
    assert cfg.std_floor(0) == 0.5
    assert cfg.std_floor(12_500) == pytest.approx(0.275)
    assert cfg.std_floor(25_000) == pytest.approx(0.05) == cfg.std_floor(10**7)
    assert linear_schedule(1, 5, 0, 0) == 5


@pytest.mark.parametrize(
    "change, message",
    [
        ({"num_elites": 1000}, "num_elites"),
        ({"horizon": 0}, "horizon"),
        ({"discount": 1.5}, "discount"),
        ({"min_std": 0.0}, "min_std"),
    ],
)
def test_config_refuses_settings_that_cannot_work(change, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(TINY, **change)


# --- replay ---------------------------------------------------------------------------------


def test_replay_shapes_and_sequences_stay_inside_episodes():
    replay = ReplayBuffer(TINY, OBS, ACT, seed=1)
    rng = np.random.default_rng(0)
    lengths = [7, 30, 3, 12]  # a 3-step episode holds no 5-step sequence
    for e, steps in enumerate(lengths):
        replay.add_episode(*_episode(rng, steps, tag=e))
    assert replay.num_steps == sum(lengths) and replay.num_episodes == 4
    obs, next_obs, action, reward, idxs, weights = replay.sample(256, 5)
    assert obs.shape == (256, OBS) and next_obs.shape == (5, 256, OBS)
    assert action.shape == (5, 256, ACT) and reward.shape == (5, 256, 1)
    assert idxs.shape == (256,) and weights.shape == (256, 1)
    tag, t0 = obs[:, 0], obs[:, 1]
    assert set(tag.tolist()) <= {0.0, 1.0, 3.0}
    for t in range(5):  # every step of the sequence is the same episode, one step later
        assert torch.equal(next_obs[t, :, 0], tag)
        assert torch.equal(next_obs[t, :, 1], t0 + t + 1)
    ends = torch.tensor([lengths[int(i)] for i in tag.tolist()], dtype=torch.float32)
    assert bool((t0 + 5 <= ends).all())


def test_per_sampling_frequency_follows_priority_alpha_and_weights_are_right():
    cfg = dataclasses.replace(TINY, per_alpha=0.6, per_beta=0.4)
    replay = ReplayBuffer(cfg, OBS, ACT, seed=3)
    replay.add_episode(*_episode(np.random.default_rng(0), 9))  # valid starts 0..4 for H = 5
    replay.update_priorities(torch.arange(5), torch.tensor([1.0, 2.0, 4.0, 8.0, 0.0]))
    priority = torch.tensor([1.0, 2.0, 4.0, 8.0, 0.0]) + cfg.per_eps
    expected = priority**0.6 / (priority**0.6).sum()
    counts = torch.zeros(9)
    for _ in range(50):
        _, _, _, _, idxs, weights = replay.sample(2000, 5)
        counts += torch.bincount(idxs, minlength=9).float()
        p = expected[idxs]
        want = (5 * p) ** -0.4
        torch.testing.assert_close(weights.squeeze(1), want / want.max())
    freq = counts / counts.sum()
    assert bool((freq[5:] == 0).all())  # starts with fewer than H steps left: never
    torch.testing.assert_close(freq[:5], expected, atol=0.006, rtol=0)  # 100k draws
    assert freq[4] < 0.005  # priority ~0 (eps only): almost never


def test_per_alpha_zero_samples_only_valid_starts_uniformly():
    """alpha = 0 is uniform replay over the starts with H steps after them (0 ** 0 is not a
    probability for the starts that have none)."""
    cfg = dataclasses.replace(TINY, per_alpha=0.0, per_beta=0.4)
    replay = ReplayBuffer(cfg, OBS, ACT, seed=4)
    rng = np.random.default_rng(2)
    for e, steps in enumerate([9, 6, 12]):  # valid starts for H = 5: 5 + 2 + 8 of 27 slots
        replay.add_episode(*_episode(rng, steps, tag=e))
    replay.update_priorities(torch.arange(3), torch.tensor([5.0, 0.0, 9.0]))
    probs = replay.probabilities(5)
    valid = probs > 0
    assert int(valid.sum()) == 15
    torch.testing.assert_close(probs[valid], torch.full((15,), 1 / 15))
    _, _, _, _, idxs, weights = replay.sample(4000, 5)
    assert bool(valid[idxs].all())
    torch.testing.assert_close(weights, torch.ones_like(weights))


def test_new_episodes_get_the_largest_priority():
    replay = _filled(episodes=1, steps=10)
    replay.update_priorities(torch.tensor([0, 1]), torch.tensor([3.0, 0.5]))
    replay.add_episode(*_episode(np.random.default_rng(1), 10))
    probs = replay.probabilities(1)
    assert probs is not None
    assert probs[10:20].max() == probs[0] and probs[12] > probs[1]


def test_replay_evicts_oldest_whole_episodes_when_full():
    cfg = dataclasses.replace(TINY, max_buffer_size=100)
    replay = ReplayBuffer(cfg, OBS, ACT)
    rng = np.random.default_rng(0)
    for e in range(10):
        replay.add_episode(*_episode(rng, 30, tag=e))
        assert replay.num_steps <= 100
    assert replay.num_episodes == 3 and replay.episodes_added == 10
    obs = replay.sample(500, 5)[0]
    assert set(obs[:, 0].tolist()) == {7.0, 8.0, 9.0}
    with pytest.raises(ValueError, match="does not fit"):
        replay.add_episode(*_episode(rng, 101))


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda o, a, r: (o[:-1], a, r), "obs must be"),
        (lambda o, a, r: (o, a[:, :1], r), "action must be"),
        (lambda o, a, r: (o, a, r[:-1]), "reward must be"),
        (lambda o, a, r: (o, a * 3, r), r"\[-1, 1\]"),
        (lambda o, a, r: (o, a, np.full_like(r, np.nan)), "NaN"),
    ],
)
def test_replay_refuses_bad_episodes_and_keeps_the_rest(mutate, message):
    replay = _filled(episodes=2, steps=10)
    before = replay.sample(8, 5)
    with pytest.raises(ValueError, match=message):
        replay.add_episode(*mutate(*_episode(np.random.default_rng(5), 10)))
    assert replay.num_steps == 20 and replay.num_episodes == 2
    assert replay.sample(8, 5)[0].shape == before[0].shape


def test_replay_state_round_trips_onto_the_same_episodes():
    a = _filled(seed=2)
    a.sample(16, 5)
    a.update_priorities(torch.tensor([0, 3, 40]), torch.tensor([5.0, 0.1, 2.0]))
    state = a.state_dict()
    b = ReplayBuffer(TINY, OBS, ACT, episode_length=30, seed=9)  # another RNG
    rng = np.random.default_rng(2)
    for e in range(4):
        b.add_episode(*_episode(rng, 30, tag=e))
    b.load_state_dict(state)
    for x, y in zip(a.sample(32, 5), b.sample(32, 5), strict=True):
        assert torch.equal(x, y)
    short = _filled(episodes=3, seed=2)
    with pytest.raises(ValueError, match="re-add exactly"):
        short.load_state_dict(state)


# --- the model ------------------------------------------------------------------------------


def test_shapes_of_every_model_head():
    cfg = TINY
    model = TOLD(cfg, OBS, ACT)
    model.reset_parameters(torch.Generator().manual_seed(0))
    obs, a = torch.randn(7, OBS), torch.rand(7, ACT) * 2 - 1
    z = model.h(obs)
    assert z.shape == (7, cfg.latent_dim)
    z_next, r = model.next(z, a)
    assert z_next.shape == (7, cfg.latent_dim) and r.shape == (7, 1)
    q1, q2 = model.Q(z, a)
    assert q1.shape == q2.shape == (7, 1)
    assert bool((r == 0).all() and (q1 == 0).all())  # official init: zero last layers
    mu = model.pi(z)
    noisy = model.pi(z, 0.5, torch.randn(7, ACT))
    assert mu.shape == noisy.shape == (7, ACT)
    assert bool((noisy.abs() < 1).all()) and bool(((noisy - mu).abs() <= 0.3 + 1e-6).all())
    batched = model.h(torch.randn(3, 4, OBS))  # any leading shape
    assert batched.shape == (3, 4, cfg.latent_dim)
    with pytest.raises(ValueError, match="eps"):
        model.pi(z, 0.5)


# --- planning -------------------------------------------------------------------------------


class _QuadraticReward(nn.Module):
    """Stand-in reward head with a known optimum: R(z, a) = -|a - target|^2."""

    def __init__(self, latent_dim: int, target: torch.Tensor):
        super().__init__()
        self.latent_dim = latent_dim
        self.target = target

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = x[..., self.latent_dim :]
        return -((a - self.target) ** 2).sum(-1, keepdim=True)


class _Constant(nn.Module):
    """Stand-in head that ignores its input: static dynamics (z' = 0) or values Q = 0."""

    def __init__(self, out_dim: int):
        super().__init__()
        self.out_dim = out_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.zeros((*x.shape[:-1], self.out_dim))


def test_mppi_beats_random_samples_on_a_known_model():
    cfg = dataclasses.replace(TINY, num_samples=128, num_elites=16, iterations=6)
    agent = TDMPC(cfg, OBS, ACT, seed=0)
    target = torch.tensor([0.6, -0.4])
    agent.model.reward_head = _QuadraticReward(cfg.latent_dim, target)
    agent.model.dynamics = _Constant(cfg.latent_dim)
    agent.model.q1, agent.model.q2 = _Constant(1), _Constant(1)
    obs = torch.randn(4, OBS, generator=torch.Generator().manual_seed(0))
    actions, mean = agent.plan(obs, step=LATE, eval_mode=True)
    assert actions.shape == (4, ACT) and mean.shape == (4, 5, ACT)

    def reward(a: torch.Tensor) -> torch.Tensor:
        return -((a - target) ** 2).sum(-1)

    uniform = torch.rand(10_000, ACT, generator=torch.Generator().manual_seed(1)) * 2 - 1
    random_mean = reward(uniform).mean()  # about -1.19
    assert bool((reward(actions) > random_mean).all())
    # Near the optimum (0 reward), at every step of the horizon: 40 agent seeds gave at
    # most 0.19 off in one coordinate (the elites' weights are close to uniform at T = 0.5).
    assert bool((reward(actions) > -0.1).all())
    assert float((mean - target).abs().max()) < 0.25
    explore, _ = agent.plan(obs, step=LATE, eval_mode=False)  # elite + exploration noise
    assert bool((reward(explore) > random_mean).all())


PLAN_SEEDS = 20  # seeded inputs per mode: before row-invariant heads, ~1 in 4 broke the bits


@pytest.mark.parametrize("eval_mode", [True, False])
def test_batched_plan_equals_per_row_plans_and_the_official_loop(eval_mode):
    # Bit for bit on CPU, for every input: 20 seeded draws of states, previous plans and
    # which rows have one (and batch sizes 1 to 7), so the test neither passes nor fails by
    # luck. Rows of a batch sit at unaligned addresses and at other offsets of the batched
    # kernels than alone (MKL GEMMs and ELU round by both): this catches either regressing.
    agent = _agent()
    step = 3000  # horizon 3 (TINY schedule) from a 4-step previous plan
    inputs = torch.Generator().manual_seed(2024)
    for trial in range(PLAN_SEEDS):
        n = 5 if trial < 2 else 1 + trial % 7
        obs = torch.randn(n, OBS, generator=inputs)
        prev = torch.randn(n, 4, ACT, generator=inputs).clamp(-1, 1)  # a plan of another horizon
        has_prev = torch.rand(n, generator=inputs) < 0.6
        has_prev[0] = trial % 2 == 0  # both kinds of first row
        seeds = [10 + 100 * trial + i for i in range(n)]
        gens = [torch.Generator().manual_seed(sd) for sd in seeds]
        actions, mean = agent.plan(
            obs, step=step, eval_mode=eval_mode, prev_mean=prev, has_prev=has_prev, generators=gens
        )
        horizon = agent.cfg.planning_horizon(step)
        assert actions.shape == (n, ACT) and mean.shape == (n, horizon, ACT)
        assert bool((actions.abs() <= 1).all())
        for i in range(n):
            a_i, m_i = agent.plan(
                obs[i : i + 1],
                step=step,
                eval_mode=eval_mode,
                prev_mean=prev[i : i + 1],
                has_prev=has_prev[i : i + 1],
                generators=[torch.Generator().manual_seed(seeds[i])],
            )
            assert torch.equal(a_i[0], actions[i]) and torch.equal(m_i[0], mean[i]), (trial, i)
            a_s, m_s = plan_single(
                agent,
                obs[i],
                step=step,
                eval_mode=eval_mode,
                prev_mean=prev[i] if has_prev[i] else None,
                generator=torch.Generator().manual_seed(seeds[i]),
            )
            assert torch.equal(a_s, actions[i]) and torch.equal(m_s, mean[i]), (trial, i)


def test_eval_action_is_an_elite_drawn_by_score_without_noise_as_official():
    agent = _agent()
    obs = torch.randn(3, OBS)

    def run(eval_mode: bool, seed: int) -> torch.Tensor:
        gens = [torch.Generator().manual_seed(seed + i) for i in range(3)]
        a, _ = agent.plan(obs, step=LATE, eval_mode=eval_mode, generators=gens)
        return a

    assert torch.equal(run(True, 0), run(True, 0))  # reproducible from the generators
    assert not torch.equal(run(False, 0), run(False, 50))
    # Same draws up to the final elite choice: training adds std * noise to the eval action.
    evaluated, explored = run(True, 7), run(False, 7)
    assert not torch.equal(evaluated, explored)
    # The eval action is one elite's first action, not the plan's mean: it is one of the
    # sampled sequences, so with a different choice seed it differs from the mean's.
    _, mean = agent.plan(obs, step=LATE, eval_mode=True, generators=[
        torch.Generator().manual_seed(7 + i) for i in range(3)])  # fmt: skip
    assert not torch.equal(evaluated, mean[:, 0].clamp(-1, 1))
    # The draws are the official loop's, row by row (the final elite choice included).
    a1, _ = agent.plan(obs, step=LATE, eval_mode=True, generators=[
        torch.Generator().manual_seed(3 + i) for i in range(3)])  # fmt: skip
    a2, _ = plan_single(agent, obs[1], step=LATE, eval_mode=True,
                              generator=torch.Generator().manual_seed(4))  # fmt: skip
    assert torch.equal(a1[1], a2)
    a, _ = agent.plan(obs, step=LATE, eval_mode=False)  # the agent's own generator
    assert a.shape == (3, ACT)


def test_rows_draw_their_own_noise_from_the_shared_generator():
    agent = _agent(dataclasses.replace(TINY, mixture_coef=0.0))  # no policy trajectories
    obs = torch.randn(1, OBS).repeat(4, 1)  # one state, four rows
    actions, mean = agent.plan(obs, step=LATE, eval_mode=False)
    assert mean.shape == (4, 5, ACT)
    assert len({tuple(a.tolist()) for a in actions}) == 4  # independent draws per row


def test_warm_start_shifts_the_previous_plan_per_row():
    agent = _agent()
    prev = torch.arange(2 * 5 * ACT, dtype=torch.float32).reshape(2, 5, ACT)
    mean = agent._warm_start(2, 5, prev, torch.tensor([True, False]))
    assert torch.equal(mean[0, :4], prev[0, 1:]) and bool((mean[0, 4] == 0).all())
    assert bool((mean[1] == 0).all())
    longer = agent._warm_start(2, 3, prev, None)  # H = 3 < H' = 5: the next three steps
    assert torch.equal(longer, prev[:, 1:4])
    with pytest.raises(ValueError, match="prev_mean"):
        agent._warm_start(3, 5, prev, None)


def test_plan_refuses_bad_shapes():
    agent = _agent()
    with pytest.raises(ValueError, match="obs must be"):
        agent.plan(torch.randn(2, OBS + 1), step=0, eval_mode=True)
    with pytest.raises(ValueError, match="generators"):
        agent.plan(torch.randn(2, OBS), step=0, eval_mode=True, generators=[torch.Generator()])


def test_seed_phase_helpers():
    agent = _agent()
    assert agent.seeding(TINY.seed_steps - 1) and not agent.seeding(TINY.seed_steps)
    u = agent.random_actions(1000)
    assert u.shape == (1000, ACT) and float(u.min()) >= -1 and float(u.max()) <= 1
    assert float(u.mean().abs()) < 0.1


# --- learning -------------------------------------------------------------------------------


class _FixedBatch:
    """Stand-in for ReplayBuffer that returns the same batch every time (no PER)."""

    def __init__(self, replay: ReplayBuffer, batch_size: int, horizon: int):
        self.batch = replay.sample(batch_size, horizon)
        self.priorities: list[torch.Tensor] = []

    def sample(self, batch_size: int, horizon: int):
        return self.batch

    def update_priorities(self, idxs: torch.Tensor, priorities: torch.Tensor) -> None:
        self.priorities.append(priorities)


def test_updates_reduce_the_loss_on_a_fixed_batch():
    agent = _agent(scramble=False)
    fixed = _FixedBatch(_filled(), TINY.batch_size, TINY.horizon)
    losses = [agent.update(fixed, step=100 + i)["total_loss"] for i in range(40)]  # type: ignore[arg-type]
    assert all(math.isfinite(x) for x in losses)
    assert losses[-1] < 0.5 * losses[0]
    assert fixed.priorities[-1].shape == (TINY.batch_size, 1)


def test_update_sets_priorities_and_the_target_follows_every_second_update():
    agent = _agent()
    replay = _filled()
    before = replay._priority.clone()
    targets = [{k: v.clone() for k, v in agent.model_target.state_dict().items()}]
    for i in range(3):
        metrics = agent.update(replay, step=1000 + i)
        targets.append({k: v.clone() for k, v in agent.model_target.state_dict().items()})
    assert set(metrics) >= {"consistency_loss", "reward_loss", "value_loss", "pi_loss"}
    assert not torch.equal(before, replay._priority)

    def same(a, b):
        return all(torch.equal(a[k], b[k]) for k in a)

    assert not same(targets[0], targets[1])  # update 1: EMA
    assert same(targets[1], targets[2])  # update 2: none
    assert not same(targets[2], targets[3])  # update 3: EMA
    assert agent.updates == 3


def test_checkpoint_resume_gives_bit_identical_next_updates(tmp_path):
    agent, replay = _agent(seed=1), _filled(seed=4)
    for i in range(3):
        agent.update(replay, step=i)
    path = save_checkpoint(tmp_path / "agent", agent, replay)
    assert path.exists() and (tmp_path / "agent.json").exists()
    info = checkpoint_info(tmp_path / "agent")
    assert info["updates"] == 3 and info["replay"]["episodes_added"] == 4
    expected = [agent.update(replay, step=3 + i) for i in range(2)]
    plan_expected = agent.plan(torch.ones(2, OBS), step=LATE, eval_mode=False)

    resumed, replay2 = _agent(seed=7), _filled(seed=4)  # other init; the same episodes
    replay2._priority.fill_(0.5)  # priorities and RNG must come from the checkpoint
    load_checkpoint(tmp_path / "agent", resumed, replay2)
    got = [resumed.update(replay2, step=3 + i) for i in range(2)]
    assert got == expected
    plan_got = resumed.plan(torch.ones(2, OBS), step=LATE, eval_mode=False)
    assert all(torch.equal(x, y) for x, y in zip(plan_expected, plan_got, strict=True))
    mine, theirs = agent.state_dict(), resumed.state_dict()
    assert set(mine) == set(theirs)
    for k, v in mine.items():
        assert torch.equal(v, theirs[k]), k


def test_a_checkpoint_that_does_not_fit_changes_nothing(tmp_path):
    agent, replay = _agent(seed=1), _filled(seed=4)
    agent.update(replay, step=0)
    save_checkpoint(tmp_path / "ckpt.safetensors", agent, replay)
    fresh = _agent(seed=2)
    before = fresh.state_dict()
    with pytest.raises(ValueError, match="re-add exactly"):
        load_checkpoint(tmp_path / "ckpt.safetensors", fresh, _filled(episodes=2, seed=4))
    assert all(torch.equal(v, fresh.state_dict()[k]) for k, v in before.items())
    other = TDMPC(dataclasses.replace(TINY, mlp_dim=16), OBS, ACT)
    with pytest.raises(ValueError, match="shape"):
        load_checkpoint(tmp_path / "ckpt.safetensors", other)
    with pytest.raises(ValueError, match="obs_dim"):
        load_checkpoint(tmp_path / "ckpt.safetensors", TDMPC(TINY, OBS + 1, ACT))


def test_policy_weights_publish_through_safetensors():
    from safetensors.torch import load, save

    agent = _agent(seed=3)
    blob = save({k: v.contiguous() for k, v in agent.policy_state_dict().items()})
    actor = TDMPC(TINY, OBS, ACT, seed=99)
    actor.load_policy_state_dict(load(blob))
    obs = torch.randn(2, OBS)
    gens = lambda: [torch.Generator().manual_seed(i) for i in range(2)]  # noqa: E731
    a = agent.plan(obs, step=LATE, eval_mode=True, generators=gens())
    b = actor.plan(obs, step=LATE, eval_mode=True, generators=gens())
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
