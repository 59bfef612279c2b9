"""The layout shows the architecture: the learner needs no MuJoCo, diffusers or reward-server
code; `tadpole.common` is torch-free; the client and the Gymnasium wrappers do not import each
other; the task table's sizes are the real envs' sizes."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

BLOCKER = """
import importlib.abc, sys

class Block(importlib.abc.MetaPathFinder):
    def __init__(self, names):
        self.names = names
    def find_spec(self, name, path=None, target=None):
        if any(name == n or name.startswith(n + ".") for n in self.names):
            raise ImportError(f"blocked in this test: {name}")
        return None

sys.meta_path.insert(0, Block(BLOCKED))
"""


def run_blocked(blocked: list[str], code: str) -> subprocess.CompletedProcess[str]:
    """Runs `code` in a fresh interpreter where importing any of `blocked` fails."""
    script = f"BLOCKED = {blocked!r}\n{BLOCKER}\n{textwrap.dedent(code)}"
    return subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300
    )


def test_the_learner_builds_without_mujoco_diffusers_or_the_server(tmp_path):
    out = run_blocked(
        ["mujoco", "dm_control", "metaworld", "gymnasium", "diffusers", "tadpole.server"],
        f"""
        from tadpole.learner.config import LearnConfig
        from tadpole.learner.core import Learner
        learner = Learner(LearnConfig(task="humanoid-walk", run_dir={str(tmp_path)!r},
                                      preset="cpu-small", tensorboard=False))
        print(learner.obs_dim, learner.action_dim, learner.episode_steps)
        """,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-3:] == ["67", "21", "150"]


def test_common_is_torch_free_and_gym_does_not_import_the_client():
    out = run_blocked(
        ["torch", "diffusers", "mujoco", "tadpole.server", "tadpole.client"],
        """
        import tadpole.common.batcher, tadpole.common.channels, tadpole.common.episodes
        import tadpole.common.scoring, tadpole.common.tasks, tadpole.common.wire
        import tadpole.actor.learner_link, tadpole.actor.links, tadpole.actor.reward_link
        import tadpole.actor.sinks
        import tadpole.gym
        """,
    )
    assert out.returncode == 0, out.stderr


def test_the_task_table_matches_the_envs():
    pytest.importorskip("mujoco")
    from tadpole.actor import rendering

    rendering.ensure_gl_backend()
    from tadpole.actor.envs import make_env
    from tadpole.common.tasks import TASK_SIZES, VIDEO_TASKS

    for name, sizes in TASK_SIZES.items():
        env = make_env(name, render_size=16, render_quality="fast")
        try:
            got = (env.observation_space.shape, env.action_space.shape, env.max_episode_steps)
            assert got == ((sizes.obs_dim,), (sizes.action_dim,), sizes.episode_steps), name
            if name in VIDEO_TASKS:
                assert env.default_prompt == VIDEO_TASKS[name].prompt
        finally:
            env.close()
