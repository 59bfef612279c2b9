"""The RL libraries people already use, rewarded by a TADPoLe reward server.

- `tadpole.integrations.sb3`: a Stable-Baselines3 VecEnv wrapper (one request per step for all
  sub-envs); the `sb3` extra.
- `tadpole.integrations.rllib`: the Gymnasium wrappers inside RLlib's EnvRunners; the `rllib`
  extra.
- `tadpole.integrations.envs`: registered Gymnasium ids for the TADPoLe tasks
  (`gym.make("tadpole/HumanoidStand-v0", prompt=..., reward_server=...)`); the `sim` extra.
- `scripts/cleanrl_ppo.py` (in the repository): a CleanRL-style single-file PPO; the `cleanrl`
  extra.

Each module imports its library on import and, if it is missing, says in one line which extra
installs it. The rewards, seeds and noise levels are those of `tadpole.gym`.
"""
