"""CleanRL-style PPO (continuous actions) in one file, rewarded by a TADPoLe reward server.

    python scripts/cleanrl_ppo.py --env-id InvertedPendulum-v5 \
        --prompt "a pole balanced upright" --reward-server 127.0.0.1:50051

CleanRL's `ppo_continuous_action.py`, shortened, with one change that matters: the vector env
is wrapped in `tadpole.gym.TadpoleVectorReward`, so each step's frames of all `--num-envs`
sub-envs are scored in ONE request and the agent learns from the text reward alone (the env's
own reward is `info["gt_reward"]`, logged beside it). The policy sees the env's state
observations; the frames only make the reward. Needs the `cleanrl` extra (torch, gymnasium)
and the env's own dependencies (MuJoCo envs: `gymnasium[mujoco]`, in the `sim` extra). The
bearer token is `--token` or `TADPOLE_TOKEN`.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

try:
    import gymnasium as gym
    import torch
    from torch import nn
    from torch.distributions.normal import Normal
except ModuleNotFoundError as e:
    from tadpole.common.extras import hint

    sys.exit(hint(e.name or "", "cleanrl", "scripts/cleanrl_ppo.py") or str(e))

from tadpole.client import RewardClient, TadpoleVectorReward


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env-id", default="InvertedPendulum-v5", help="a Gymnasium id that renders")
    p.add_argument(
        "--prompt", default="a pole balanced upright", help="what the frames should show"
    )
    p.add_argument("--reward-server", default="127.0.0.1:50051", help="HOST:PORT of tadpole serve")
    p.add_argument("--token", default=os.environ.get("TADPOLE_TOKEN"), help="bearer token")
    p.add_argument("--size", type=int, default=64, help="render width and height in pixels")
    p.add_argument("--seed", type=int, default=1, help="seeds torch, numpy, the envs, the rewards")
    p.add_argument("--total-timesteps", type=int, default=100_000, help="env steps in all")
    p.add_argument("--num-envs", type=int, default=4, help="sub-envs: one request for all per step")
    p.add_argument("--num-steps", type=int, default=64, help="steps per sub-env per rollout")
    p.add_argument("--learning-rate", type=float, default=3e-4, help="Adam's step size")
    p.add_argument("--gamma", type=float, default=0.99, help="discount")
    p.add_argument("--gae-lambda", type=float, default=0.95, help="GAE's lambda")
    p.add_argument("--num-minibatches", type=int, default=4, help="minibatches per epoch")
    p.add_argument("--update-epochs", type=int, default=4, help="epochs per rollout")
    p.add_argument("--clip-coef", type=float, default=0.2, help="PPO's ratio clip")
    p.add_argument("--ent-coef", type=float, default=0.0, help="entropy bonus")
    p.add_argument("--vf-coef", type=float, default=0.5, help="value loss weight")
    p.add_argument("--max-grad-norm", type=float, default=0.5, help="gradient clip")
    return p.parse_args(argv)


def layer(i: int, o: int, std: float = float(np.sqrt(2))) -> nn.Linear:
    lin = nn.Linear(i, o)
    nn.init.orthogonal_(lin.weight, std)
    nn.init.constant_(lin.bias, 0.0)
    return lin


class Agent(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int):
        super().__init__()
        self.critic = nn.Sequential(
            layer(obs_dim, 64), nn.Tanh(), layer(64, 64), nn.Tanh(), layer(64, 1, 1.0)
        )
        self.actor_mean = nn.Sequential(
            layer(obs_dim, 64), nn.Tanh(), layer(64, 64), nn.Tanh(), layer(64, act_dim, 0.01)
        )
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def value(self, x: torch.Tensor) -> torch.Tensor:
        return self.critic(x)

    def act(
        self, x: torch.Tensor, action: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        mean = self.actor_mean(x)
        dist = Normal(mean, self.actor_logstd.expand_as(mean).exp())
        if action is None:
            action = dist.sample()
        return action, dist.log_prob(action).sum(1), dist.entropy().sum(1), self.critic(x)


def make_envs(args: argparse.Namespace, client: RewardClient) -> gym.vector.VectorEnv:
    def one() -> gym.Env:
        env = gym.make(args.env_id, render_mode="rgb_array", width=args.size, height=args.size)
        return gym.wrappers.ClipAction(env)

    envs = gym.vector.SyncVectorEnv([one] * args.num_envs)
    envs = TadpoleVectorReward(envs, args.prompt, client, seed=args.seed)
    return gym.wrappers.vector.RecordEpisodeStatistics(envs)  # returns of the text reward


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    batch = args.num_envs * args.num_steps
    minibatch = batch // args.num_minibatches
    iterations = max(1, args.total_timesteps // batch)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)

    client = RewardClient(args.reward_server, token=args.token)
    envs = make_envs(args, client)
    obs_dim = envs.single_observation_space.shape[0]
    act_dim = envs.single_action_space.shape[0]
    agent = Agent(obs_dim, act_dim)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)

    n, t = args.num_envs, args.num_steps
    obs_buf = torch.zeros((t, n, obs_dim))
    act_buf = torch.zeros((t, n, act_dim))
    logp_buf, rew_buf, done_buf, val_buf = (torch.zeros((t, n)) for _ in range(4))
    returns: list[float] = []
    gt_total = 0.0
    start = time.time()
    obs, _ = envs.reset(seed=args.seed)
    next_obs, next_done = torch.tensor(obs, dtype=torch.float32), torch.zeros(n)
    for iteration in range(1, iterations + 1):
        for step in range(t):
            obs_buf[step], done_buf[step] = next_obs, next_done
            with torch.no_grad():
                action, logp, _, value = agent.act(next_obs)
            val_buf[step], act_buf[step], logp_buf[step] = value.flatten(), action, logp
            obs, reward, term, trunc, info = envs.step(action.numpy())
            rew_buf[step] = torch.tensor(reward, dtype=torch.float32)
            gt_total += float(np.sum(info["gt_reward"]))
            next_obs = torch.tensor(obs, dtype=torch.float32)
            next_done = torch.tensor(np.logical_or(term, trunc), dtype=torch.float32)
            if "episode" in info:
                returns += [float(r) for r in info["episode"]["r"][info["_episode"]]]
        with torch.no_grad():  # GAE
            advantages = torch.zeros_like(rew_buf)
            last = torch.zeros(n)
            next_value = agent.value(next_obs).flatten()
            for s in reversed(range(t)):
                not_done = 1.0 - (next_done if s == t - 1 else done_buf[s + 1])
                following = next_value if s == t - 1 else val_buf[s + 1]
                delta = rew_buf[s] + args.gamma * following * not_done - val_buf[s]
                last = delta + args.gamma * args.gae_lambda * not_done * last
                advantages[s] = last
            targets = advantages + val_buf
        b_obs, b_act = obs_buf.reshape(-1, obs_dim), act_buf.reshape(-1, act_dim)
        b_logp, b_adv = logp_buf.reshape(-1), advantages.reshape(-1)
        b_ret, b_val = targets.reshape(-1), val_buf.reshape(-1)
        order = np.arange(batch)
        for _ in range(args.update_epochs):
            np.random.shuffle(order)
            for lo in range(0, batch, minibatch):
                mb = order[lo : lo + minibatch]
                _, logp, entropy, value = agent.act(b_obs[mb], b_act[mb])
                ratio = (logp - b_logp[mb]).exp()
                adv = (b_adv[mb] - b_adv[mb].mean()) / (b_adv[mb].std() + 1e-8)
                clipped = torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)
                pg_loss = torch.max(-adv * ratio, -adv * clipped).mean()
                v_loss = 0.5 * ((value.flatten() - b_ret[mb]) ** 2).mean()
                loss = pg_loss - args.ent_coef * entropy.mean() + args.vf_coef * v_loss
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                optimizer.step()
        explained = 1 - float(np.var((b_ret - b_val).numpy()) / (np.var(b_ret.numpy()) + 1e-8))
        print(
            f"iteration {iteration}/{iterations}: {iteration * batch} env steps, "
            f"value loss {v_loss.item():.3f}, explained variance {explained:.2f}"
        )
    envs.close()
    client.close()
    mean = float(np.mean(returns)) if returns else float("nan")
    steps = iterations * batch
    print(
        f"done: {iterations * batch} env steps in {time.time() - start:.0f} s, {len(returns)} "
        f"episodes, mean text return {mean:.2f}, gt reward per step {gt_total / steps:.2f}"
    )


if __name__ == "__main__":
    main()
