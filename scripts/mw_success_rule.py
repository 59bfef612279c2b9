"""The two Meta-World success rules on noisy scripted policies (docs/paper-fidelity.md).

The authors count an evaluation episode as a success when its LAST step's info['success'] is
set (src/train_mw.py); any-step success is what this project counted before. A scripted
Meta-World policy with Gaussian action noise often succeeds mid-episode and then loses it, so
the two rules differ there.

    python scripts/mw_success_rule.py [--noise 0.5] [--episodes 10]
"""

from __future__ import annotations

import argparse

import metaworld.policies as policies
import numpy as np

from tadpole.actor import envs
from tadpole.learner.evaluations import succeeded

POLICIES = {
    "mw-door-open": policies.SawyerDoorOpenV3Policy,
    "mw-lever-pull": policies.SawyerLeverPullV3Policy,
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--noise", type=float, default=0.5, help="action noise std")
    parser.add_argument("--episodes", type=int, default=10)
    args = parser.parse_args()
    print("| task | success, last step (authors') | success, any step |")
    print("|---|---|---|")
    for task, make_policy in POLICIES.items():
        env = envs.make_env(task, seed=0, render_size=16, render_quality="fast")
        policy, rng = make_policy(), np.random.default_rng(0)
        last = anywhere = 0
        try:
            for e in range(args.episodes):
                env.reset(seed=e)
                flags = []
                for _ in range(env.max_episode_steps):
                    state = env.sim.env._get_obs()  # the full state the scripted policy reads
                    action = policy.get_action(state) + args.noise * rng.standard_normal(4)
                    _, _, terminated, truncated, info = env.step(np.clip(action, -1, 1))
                    flags.append(bool(info.get("success", 0.0)))
                    if terminated or truncated:
                        break
                last += succeeded(np.array(flags))
                anywhere += succeeded(np.array(flags), "any")
        finally:
            env.close()
        n = args.episodes
        print(f"| {task} | {last / n:.2f} | {anywhere / n:.2f} |")


if __name__ == "__main__":
    main()
