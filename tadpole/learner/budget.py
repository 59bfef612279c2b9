"""The learner's step budget: what it promises for `train_steps` env steps, and when it is done.

The learner owns "done" for every way it is run (`tadpole run` locally or on Ray, compose):
it is trained once `train_steps` training env steps are in and the updates owed for them are
done. It trains on no env step past the budget: every episode is logged whole (acknowledged
episodes are never lost), but the one that crosses the budget enters the replay cut at the
budget (a time-limit cut, as an episode's end is anyway), and one that arrives once the
budget is full enters it not at all. So a run stops at the steps asked for however many
actors had an episode in flight. A resume refills the replay from the log under the budget
its checkpoint was written with, then goes on under the new one. Updates start once
`seed_steps` are in (the official TD-MPC loop), so a budget within seeding owes none.
"""

from __future__ import annotations

import dataclasses

from tadpole.common.episodes import Episode


def promised_updates(env_steps: int, train_steps: int, seed_steps: int, per_step: float) -> int:
    """Updates owed once `env_steps` are in: none before seeding ends, none for a budget that
    ends within seeding, `per_step` per env step up to the budget after that."""
    steps = min(env_steps, train_steps)
    if train_steps <= seed_steps or steps < seed_steps:
        return 0
    return int(steps * per_step)


def trained(
    env_steps: int, updates: int, train_steps: int, seed_steps: int, per_step: float
) -> bool:
    """The bounded job's end: the budget's env steps are in and their updates are done."""
    owed = promised_updates(train_steps, train_steps, seed_steps, per_step)
    return env_steps >= train_steps and updates >= owed


def fit(ep: Episode, env_steps: int, train_steps: int) -> Episode | None:
    """`ep` as the budget takes it: whole, cut to the steps left, or None once it is full.
    Evaluation episodes are never cut."""
    left = train_steps - env_steps
    if ep.eval or ep.steps <= left:
        return ep
    if left <= 0:
        return None
    return dataclasses.replace(
        ep,
        obs=ep.obs[: left + 1],  # (left+1, obs_dim): the states around `left` actions
        action=ep.action[:left],
        reward=ep.reward[:left],
        text_reward=ep.text_reward[:left],
        gt_reward=ep.gt_reward[:left],
        success=ep.success[:left],
        view_rewards=ep.view_rewards[:left],
        extra={**ep.extra, "cut_at_budget_from": float(ep.steps)},
    )
