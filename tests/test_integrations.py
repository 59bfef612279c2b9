"""tadpole.integrations on real MuJoCo envs, scored by a real gRPC server running the mock scorer.

Stable-Baselines3's VecEnv wrapper, RLlib's env creator, the registered Gymnasium ids, and the
one-line install hint of each when its library is missing. (The README's sb3, rllib and
cleanrl examples train against a `tadpole serve` process: tests/test_readme.py.)
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import threading

import numpy as np
import pytest

if importlib.util.find_spec("gymnasium") is None or importlib.util.find_spec("mujoco") is None:
    pytest.skip("needs gymnasium and mujoco (the sim extra)", allow_module_level=True)

from tadpole.actor import rendering  # noqa: E402

rendering.ensure_gl_backend()  # before gymnasium's MuJoCo envs import mujoco

import gymnasium as gym  # noqa: E402

from tadpole.client import RewardClient, TadpoleReward  # noqa: E402
from tadpole.common.scoring import InProcessScorer  # noqa: E402
from tadpole.common.seeds import frame_seed, timestep_seed  # noqa: E402
from tadpole.server.mock import MockScorer  # noqa: E402

PROMPT = "a pole balanced upright"
SIDE = 64
HAS_SB3 = importlib.util.find_spec("stable_baselines3") is not None
HAS_RAY = importlib.util.find_spec("ray") is not None


class RecordingScorer(MockScorer):
    """The mock scorer, recording each request's frame shape."""

    def __init__(self):
        super().__init__()
        self.shapes: list[tuple[int, ...]] = []
        self._lock = threading.Lock()

    def score(self, jobs):
        with self._lock:
            self.shapes.extend(j.frames.shape for j in jobs)
        return super().score(jobs)


@pytest.fixture
def scored(serve):
    scorer = RecordingScorer()
    server = serve(scorer_factory=lambda: scorer)
    address = f"127.0.0.1:{server.port}"
    with RewardClient(address) as client:
        yield scorer, client, address


def pendulum() -> gym.Env:
    return gym.make("InvertedPendulum-v5", render_mode="rgb_array", width=SIDE, height=SIDE)


def actions(steps: int, n: int) -> np.ndarray:
    return np.random.default_rng(7).uniform(-1, 1, (steps, n, 1)).astype(np.float32)


def single_env_rewards(client, acts: np.ndarray, reset_seed: int, seed: int) -> list[float]:
    """Sub-env 0's first episode through `TadpoleReward` alone: the reference."""
    env = TadpoleReward(pendulum(), PROMPT, client, seed=seed)
    try:
        env.reset(seed=reset_seed)
        out = []
        for a in acts:
            _, reward, terminated, truncated, _ = env.step(a)
            out.append(float(reward))
            if terminated or truncated:
                break
        return out
    finally:
        env.close()


# --- Stable-Baselines3 ----------------------------------------------------------------------


@pytest.mark.skipif(not HAS_SB3, reason="needs the sb3 extra")
@pytest.mark.parametrize(
    "subprocess_envs",
    [False, pytest.param(True, marks=pytest.mark.slow)],  # 3 worker processes: minutes loaded
    ids=["dummy", "subproc"],
)
def test_sb3_vec_env_costs_one_request_per_step_with_the_gym_wrappers_rewards(
    scored, subprocess_envs
):
    from tadpole.integrations.sb3 import make_vec_env

    scorer, client, _ = scored
    n, steps = 3, 14
    acts = actions(steps, n)  # big pushes: the pendulum falls, SB3 resets sub-envs
    venv = make_vec_env(
        pendulum, n, PROMPT, client, seed=3, reward_seed=9, subprocess=subprocess_envs
    )
    try:
        venv.reset()  # sub-env i resets with seed 3 + i
        history = [venv.step(a) for a in acts]
    finally:
        venv.close()
    assert scorer.shapes == [(n, SIDE, SIDE, 3)] * steps  # ONE request per step, all N frames
    episode, step = np.zeros(n, int), np.zeros(n, int)
    for _, rewards, dones, infos in history:
        for i in range(n):
            assert infos[i]["reward_seed"] == frame_seed(9, i, episode[i], step[i])
            assert infos[i]["timestep_seed"] == timestep_seed(9, i, episode[i])
            assert rewards[i] == pytest.approx(infos[i]["text_reward"], abs=1e-6)  # replace
            assert "tadpole_frame" not in infos[i]
            step[i] += 1
            if dones[i]:
                episode[i], step[i] = episode[i] + 1, 0
    assert episode.sum() > 0, "expected some resets"
    first = [float(h[1][0]) for h in history]
    reference = single_env_rewards(client, acts[:, 0], reset_seed=3, seed=9)
    assert first[: len(reference)] == pytest.approx(reference, abs=1e-5)  # the last frame too


@pytest.mark.skipif(not HAS_SB3, reason="needs the sb3 extra")
def test_sb3_refuses_sub_envs_that_put_no_frame_in_their_infos(scored):
    from stable_baselines3.common.vec_env import DummyVecEnv

    from tadpole.integrations.sb3 import TadpoleVecReward, make_vec_env

    _, client, _ = scored
    venv = TadpoleVecReward(DummyVecEnv([pendulum]), PROMPT, client)
    try:
        venv.reset()
        with pytest.raises(ValueError, match="wrap each in tadpole.integrations.sb3.FrameInInfo"):
            venv.step(np.zeros((1, 1), np.float32))
    finally:
        venv.close()
    with pytest.raises(ValueError, match="n_envs must be a positive int"):
        make_vec_env(pendulum, 0, PROMPT, client)


# --- RLlib ----------------------------------------------------------------------------------


@pytest.mark.skipif(not HAS_RAY, reason="needs the rllib extra")
def test_rllib_env_creator_vectorises_into_one_request_and_seeds_each_runner_apart(scored):
    from ray.rllib.env.env_context import EnvContext

    from tadpole.gym import TadpoleVectorReward
    from tadpole.integrations.rllib import env_creator

    scorer, _, address = scored
    config = {"env": "InvertedPendulum-v5", "prompt": PROMPT, "seed": 5, "reward_server": address}
    config |= {"env_kwargs": {"width": SIDE, "height": SIDE}}
    vector = env_creator({**config, "num_envs": 2})  # RLlib's "vector_entry_point" mode
    assert isinstance(vector, TadpoleVectorReward) and vector.num_envs == 2
    try:
        vector.reset(seed=0)
        for _ in range(3):
            vector.step(np.zeros((2, 1), np.float32))
    finally:
        vector.close()
    assert scorer.shapes == [(2, SIDE, SIDE, 3)] * 3
    seeds = set()
    for worker, index in [(1, 0), (1, 1), (2, 0)]:  # the "sync" mode: one env per sub-env
        env = env_creator(EnvContext(config, worker_index=worker, vector_index=index))
        assert isinstance(env, TadpoleReward)
        seeds.add(env.settings.seed)
        env.close()
    assert len(seeds) == 3


@pytest.mark.skipif(not HAS_RAY, reason="needs the rllib extra")
@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({"env": "InvertedPendulum-v5", "prompt": "x"}, "needs 'reward_server'"),
        ({"env": "InvertedPendulum-v5", "reward_server": "h:1"}, "needs 'prompt'"),
        ({"env": "x", "prompt": "x", "reward_server": "h:1", "promt": "x"}, "unknown env_config"),
    ],
)
def test_rllib_env_creator_refuses_a_bad_env_config_in_one_line(config, message):
    from tadpole.integrations.rllib import env_creator

    with pytest.raises(ValueError, match=message):
        env_creator(config)


@pytest.mark.slow  # a Ray head and one remote EnvRunner process
@pytest.mark.skipif(not HAS_RAY, reason="needs the rllib extra")
@pytest.mark.timeout(900)
def test_rllib_trains_with_a_remote_env_runner_that_makes_one_request_per_step(scored):
    """PPO with one remote EnvRunner (its own process, its own client): each step of its two
    sub-envs is ONE request to the server (the README's example runs the local EnvRunner)."""
    import ray
    from ray.rllib.algorithms.ppo import PPOConfig

    from tadpole.integrations.rllib import register

    scorer, _, address = scored
    env_config = {"env": "InvertedPendulum-v5", "env_kwargs": {"width": SIDE, "height": SIDE},
                  "prompt": PROMPT, "reward_server": address}  # fmt: skip
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        config = (
            PPOConfig()
            .environment(register(), env_config=env_config)
            .env_runners(
                num_env_runners=1,
                num_envs_per_env_runner=2,
                gym_env_vectorize_mode="vector_entry_point",
            )  # fmt: skip
            .training(train_batch_size_per_learner=64, minibatch_size=32, num_epochs=1)
            .debugging(seed=0)
        )
        algo = config.build_algo()
        try:
            runners = algo.train()["env_runners"]
        finally:
            algo.stop()
    finally:
        ray.shutdown()
    assert int(runners["num_env_steps_sampled_lifetime"]) >= 64
    # one request per step for both sub-envs (a sub-env's NEXT_STEP reset step is not scored)
    assert set(scorer.shapes) <= {(2, SIDE, SIDE, 3), (1, SIDE, SIDE, 3)}, scorer.shapes
    assert scorer.shapes.count((2, SIDE, SIDE, 3)) > scorer.shapes.count((1, SIDE, SIDE, 3))


# --- registered Gymnasium ids ---------------------------------------------------------------


def test_every_registered_id_names_a_task_make_env_knows():
    from tadpole.actor.envs import list_tasks
    from tadpole.integrations.envs import TASK_IDS

    assert set(TASK_IDS.values()) <= set(list_tasks())
    assert len(TASK_IDS) == 21  # humanoid 3, dog 4, Meta-World 12, cartpole 2
    assert TASK_IDS["tadpole/HumanoidStand-v0"] == "humanoid-stand"
    assert TASK_IDS["tadpole/MetaWorldDoorOpen-v0"] == "mw-door-open"
    assert all(env_id in gym.registry for env_id in TASK_IDS)


@pytest.mark.parametrize(
    ("env_id", "bonus"),
    [("tadpole/CartpoleSwingup-v0", 0.0), ("tadpole/MetaWorldDoorOpen-v0", 2.0)],
)
def test_a_registered_id_gives_the_text_reward_and_the_tasks_success_bonus(env_id, bonus):
    scorer = RecordingScorer()
    env = gym.make(
        env_id, client=InProcessScorer(scorer), render_size=SIDE, render_quality="fast", seed=4
    )
    try:
        env.reset(seed=0)
        for step in range(3):
            _, reward, _, _, info = env.step(env.action_space.sample())
            text = info["text_reward"]
            assert reward == pytest.approx(text + bonus * float(info.get("success", 0.0)))
            assert info["reward_seed"] == frame_seed(4, 0, 0, step)
    finally:
        env.close()
    assert scorer.shapes == [(1, SIDE, SIDE, 3)] * 3


def test_a_registered_id_needs_one_reward_source():
    with pytest.raises(ValueError, match="pass reward_server='HOST:PORT'"):
        gym.make("tadpole/CartpoleSwingup-v0")


def test_the_module_prefix_form_registers_the_ids_in_a_fresh_interpreter():
    code = (
        "import gymnasium as gym\n"
        "from tadpole.common.scoring import InProcessScorer\n"
        "from tadpole.server.mock import MockScorer\n"
        "env = gym.make('tadpole.integrations.envs:tadpole/CartpoleBalance-v0',"
        " client=InProcessScorer(MockScorer()), render_size=32, render_quality='fast')\n"
        "env.reset(seed=0)\n"
        "print(sorted(env.step(env.action_space.sample())[4]))\n"
        "env.close()\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr
    assert "'text_reward'" in out.stdout


# --- a missing extra: one line that says how to install it -----------------------------------

BLOCKER = """
import sys
class Blocker:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] == {module!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}} (blocked)", name=name)
sys.meta_path.insert(0, Blocker())
try:
    {statement}
except ModuleNotFoundError as e:
    print(type(e).__name__, e)
"""


@pytest.mark.parametrize(
    ("module", "statement", "extra"),
    [
        ("gymnasium", "from tadpole.client import TadpoleReward", "gym"),
        ("gymnasium", "from tadpole.client import TadpoleVectorReward", "gym"),
        ("gymnasium", "import tadpole.gym", "gym"),
        ("stable_baselines3", "import tadpole.integrations.sb3", "sb3"),
        ("gymnasium", "import tadpole.integrations.sb3", "sb3"),
        ("ray", "import tadpole.integrations.rllib", "rllib"),
        ("gymnasium", "import tadpole.integrations.envs", "sim"),
    ],
)
def test_a_missing_extra_is_one_line_with_its_install_command(module, statement, extra):
    code = BLOCKER.format(module=module, statement=statement)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 1, out.stdout
    assert lines[0].startswith("MissingExtra "), lines[0]
    assert f"needs the {extra!r} extra ({module} is not installed)" in lines[0]
    assert f"pip install 'tadpole-rl[{extra}]'" in lines[0]
    assert f"pip install '.[{extra}]'" in lines[0]


def test_the_cleanrl_script_without_torch_says_which_extra():
    code = BLOCKER.format(
        module="torch",
        statement="import runpy; runpy.run_path('scripts/cleanrl_ppo.py', run_name='__main__')",
    ).replace("except ModuleNotFoundError as e:", "except SystemExit as e:")
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=root
    )
    assert out.returncode == 0, out.stderr
    assert "needs the 'cleanrl' extra (torch is not installed)" in out.stdout
