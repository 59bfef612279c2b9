"""Tests of the TADPoLe environments on real MuJoCo (CPU rendering: MUJOCO_GL=egl if unset)."""

import warnings

from tadpole.actor import rendering

rendering.ensure_gl_backend()  # before anything imports mujoco

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from tadpole.actor import envs, textures  # noqa: E402

PAPER_TASKS = [
    "humanoid-stand",
    "humanoid-walk",
    "humanoid-run",
    "dog-stand",
    "dog-walk",
    "dog-trot",
    "dog-run",
    "mw-door-open",
    "mw-door-close",
    "mw-drawer-open",
    "mw-drawer-close",
    "mw-window-open",
    "mw-window-close",
    "mw-coffee-push",
    "mw-button-press",
    "mw-soccer",
    "mw-peg-insert-side",
    "mw-shelf-place",
    "mw-lever-pull",
]


def _physics_state(env: envs.TadpoleEnv) -> np.ndarray:
    """Returns the dm_control physics state (time, qpos, qvel, act) of a dm_control-backed env."""
    assert isinstance(env.sim, envs.DmControlSim)
    physics = env.sim.env.physics
    return np.concatenate([[physics.data.time], physics.get_state()])


def _rollout(env: envs.TadpoleEnv, seed: int) -> tuple[int, list[bool], list[bool]]:
    """Runs one episode with random actions; returns agent steps and the done flags."""
    rng = np.random.default_rng(seed)
    env.reset()
    terminated, truncated = [], []
    while True:
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        terminated.append(term)
        truncated.append(trunc)
        if term or trunc:
            return len(truncated), terminated, truncated


# --- pure helpers and the registry -----------------------------------------------------------


def test_step_reward_adds_the_bonus_only_on_success() -> None:
    assert envs.step_reward(1.5, True, 2.0) == 3.5
    assert envs.step_reward(1.5, 1.0, 2.0) == 3.5
    assert envs.step_reward(1.5, False, 2.0) == 1.5
    assert envs.step_reward(-0.25, 0.0, 2.0) == -0.25
    assert envs.step_reward(1.5, True, 0.0) == 1.5


def test_paper_tasks_are_listed_with_their_settings() -> None:
    names = envs.list_tasks()
    assert names[: len(PAPER_TASKS)] == PAPER_TASKS
    assert "cartpole-swingup" in names and "cheetah-run" in names and "walker-walk" in names
    assert len(names) == len(set(names))
    for name in PAPER_TASKS:
        spec = envs.task_spec(name)
        assert spec.action_repeat == 2
        if name.startswith("mw-"):
            assert spec.render_size == (448, 448) and spec.camera == "corner2"
            assert spec.success_bonus == 2.0 and spec.episode_steps == 400
            assert spec.task == name[3:] + "-v3"
        else:
            assert spec.episode_steps == 300 and spec.success_bonus == 0.0 and spec.camera == 0
    assert envs.task_spec("humanoid-run").prompt == "a person running"
    assert envs.task_spec("dog-trot").prompt == "a dog trotting"
    assert envs.task_spec("mw-soccer").prompt == "pushing a soccer ball into the net"
    assert envs.task_spec("cheetah-run").prompt == "a cheetah running"


def test_unknown_task_name_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="unknown task 'humanoid-fly'") as err:
        envs.make_env("humanoid-fly")
    message = str(err.value)
    assert "humanoid-walk" in message and "mw-door-open" in message
    assert "cartpole-swingup" in message


def test_bad_arguments_are_clear_errors() -> None:
    with pytest.raises(ValueError, match="render_quality"):
        envs.make_env("cartpole-swingup", render_quality="ultra")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="action_repeat"):
        envs.make_env("cartpole-swingup", action_repeat=0)
    with pytest.raises(ValueError, match="unknown camera 'nope'"):
        envs.make_env("cartpole-swingup", camera="nope")


# --- Humanoid and Dog variants ---------------------------------------------------------------


@pytest.mark.parametrize("name", ["humanoid-walk", "dog-run"])
def test_episode_is_300_sim_steps_and_150_agent_steps(name: str) -> None:
    env = envs.make_env(name, render_size=32, render_quality="fast")
    try:
        assert env.max_episode_steps == 150
        steps, terminated, truncated = _rollout(env, seed=0)
        assert steps == 150 and env.sim_steps == 300
        assert truncated == [False] * 149 + [True] and not any(terminated)
        with pytest.raises(RuntimeError, match="reset"):
            env.step(np.zeros(env.sim.action_dim))
    finally:
        env.close()


def test_action_repeat_changes_agent_steps_not_sim_steps() -> None:
    env = envs.make_env("humanoid-stand", render_size=32, render_quality="fast", action_repeat=3)
    try:
        assert env.max_episode_steps == 100
        steps, _, _ = _rollout(env, seed=1)
        assert steps == 100 and env.sim_steps == 300
    finally:
        env.close()


@pytest.mark.parametrize("name", ["humanoid-run", "dog-walk"])
def test_initial_state_is_identical_across_resets_and_seeds(name: str) -> None:
    a = envs.make_env(name, seed=0, render_size=32, render_quality="fast")
    b = envs.make_env(name, seed=123, render_size=32, render_quality="fast")
    try:
        obs_a, _ = a.reset()
        state_a = _physics_state(a)
        nq, nv = a.sim.model.nq, a.sim.model.nv
        assert not np.any(state_a[1 + nq : 1 + nq + nv])  # at rest: zero velocity
        for _ in range(5):  # move away from the start, then reset
            a.step(a.action_space.sample())
        obs_again, _ = a.reset()
        obs_b, _ = b.reset()
        obs_reseeded, _ = b.reset(seed=7)
        for obs, state in [(obs_again, _physics_state(a)), (obs_reseeded, _physics_state(b))]:
            np.testing.assert_array_equal(obs, obs_a)
            np.testing.assert_array_equal(state, state_a)
        np.testing.assert_array_equal(obs_b, obs_a)
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize(
    ("name", "shape"), [("humanoid-stand", (480, 480, 3)), ("dog-stand", (512, 512, 3))]
)
def test_camera_0_frame_has_the_paper_size(name: str, shape: tuple[int, int, int]) -> None:
    env = envs.make_env(name)  # paper quality, default size
    try:
        env.reset()
        frame = env.render()
        assert frame.shape == shape and frame.dtype == np.uint8
        assert env.camera == 0 and frame.std() > 10  # a real picture, not a blank buffer
        camera_0 = mujoco.mj_id2name(env.sim.model, mujoco.mjtObj.mjOBJ_CAMERA, 0)
        assert camera_0 == ("front" if name.startswith("humanoid") else "y-axis")
    finally:
        env.close()


def test_humanoid_scene_has_grass_below_and_sky_above() -> None:
    env = envs.make_env("humanoid-walk", render_size=96, render_quality="fast")
    try:
        env.reset()
        frame = env.render().astype(int)  # (96, 96, 3)
    finally:
        env.close()
    r, g, b = np.moveaxis(frame[:12], -1, 0)  # top band: blue sky and white clouds
    assert np.mean(b >= r) > 0.95 and np.mean(b > r + 40) > 0.3 and frame[:12].mean() > 120
    r, g, b = np.moveaxis(frame[-12:], -1, 0)  # bottom band: grass (the body stands in between)
    assert np.mean((g > r + 20) & (g > b + 20)) > 0.8


@pytest.mark.parametrize("name", ["humanoid-walk", "dog-trot"])
def test_floor_is_the_authors_tinted_grass_material(name: str) -> None:
    env = envs.make_env(name, render_size=16)  # paper quality: reflectance as the model has it
    try:
        model = env.sim.model
        mat = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, "tadpole_grass")
        floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        assert model.geom_matid[floor] == mat
        np.testing.assert_allclose(model.mat_rgba[mat], [0.8, 0.9, 0.8, 1.0], rtol=1e-6)
        assert model.mat_specular[mat] == 1.0 and model.mat_shininess[mat] == 1.0
        assert model.mat_reflectance[mat] == 0.0
    finally:
        env.close()


@pytest.mark.parametrize("name", ["humanoid-walk", "dog-trot"])
def test_grass_tile_is_the_authors_1_35_m(name: str) -> None:
    """The floor renders as the authors' material does (texrepeat 100 100, not uniform, over
    the 135 m half-size plane: one tile per 1.35 m) to within 1/255 mean absolute difference;
    the 2 m tile it replaces does not."""
    import copy

    size = 128
    env = envs.make_env(name, render_size=size, render_quality="fast")
    try:
        env.reset()
        model = env.sim.model
        mat = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, "tadpole_grass")
        floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        assert model.geom_size[floor][0] == 135.0
        frame = env.render().astype(float)

        def with_material(texrepeat: tuple[float, float], uniform: int) -> np.ndarray:
            ref = copy.deepcopy(model)  # the render context caches materials: a fresh one
            ref.mat_texrepeat[mat], ref.mat_texuniform[mat] = texrepeat, uniform
            renderer = envs.FrameRenderer(ref, size, size, frozenset())
            try:
                return renderer.render(env.sim.data, env.camera).astype(float)
            finally:
                renderer.close()

        authors = with_material((100.0, 100.0), 0)
        assert np.abs(frame - authors).mean() <= 1.0  # 1/255 of the range
        assert np.abs(with_material((0.5, 0.5), 1) - authors).mean() > 2.0  # the 2 m tile
    finally:
        env.close()


def test_a_given_sky_image_appears_in_the_rendered_sky(tmp_path) -> None:
    """A user's skybox PNG (e.g. the authors' skybox.png) replaces the procedural sky; the env
    says which sky it has; bad files are refused with the reason."""
    from PIL import Image

    sky = np.zeros((300, 400, 3), np.uint8)  # 4 x 3 faces of 100 px
    sky[...] = (255, 0, 255)  # magenta: no procedural sky has it
    path = tmp_path / "sky.png"
    Image.fromarray(sky).save(path)
    env = envs.make_env("humanoid-walk", render_size=96, render_quality="fast", sky=path)
    plain = envs.make_env("humanoid-walk", render_size=96, render_quality="fast")
    try:
        env.reset(seed=1)
        plain.reset(seed=1)
        top, plain_top = env.render()[:12].astype(int), plain.render()[:12].astype(int)
        assert np.abs(top - (255, 0, 255)).max() <= 2  # the sky band is the image's colour
        assert np.abs(plain_top - (255, 0, 255)).mean() > 100
        bottom = env.render()[-12:].astype(int)
        np.testing.assert_array_equal(bottom, plain.render()[-12:])  # the grass is unchanged
        assert env.sky.startswith(f"file {path.resolve()} (sha256 ")
        assert plain.sky == textures.PROCEDURAL_SKY
    finally:
        env.close()
        plain.close()
    Image.fromarray(sky[:, :300]).save(tmp_path / "square.png")
    (tmp_path / "sky.jpg").write_bytes(b"not a png")
    cases = {
        "is not a PNG file": ("humanoid-walk", tmp_path / "sky.jpg"),
        "is 300x300; a skybox is 4 x 3 square faces": ("humanoid-walk", tmp_path / "square.png"),
        "No such file": ("dog-trot", tmp_path / "missing.png"),
        "a sky image is for the Humanoid and Dog scenes": ("mw-door-open", path),
    }
    for message, (task, file) in cases.items():
        with pytest.raises(ValueError, match=message):
            envs.make_env(task, render_size=16, render_quality="fast", sky=file)


def test_the_sky_image_reaches_the_actor_the_job_and_the_gymnasium_factory(
    tmp_path, capsys
) -> None:
    """`tadpole actor --sky` (its banner), `tadpole run --sky` (run.json, the banner, each
    actor's argv) and `gym.make(..., sky=)` all build the scene with the given sky image."""
    import dataclasses

    import gymnasium as gym
    from PIL import Image

    import tadpole.integrations.envs as gym_envs
    from tadpole.actor import process
    from tadpole.actor.config import ActorConfig
    from tadpole.common.scoring import InProcessScorer
    from tadpole.job.argv import JobArgv
    from tadpole.job.plan import RunConfig, make_plan
    from tadpole.job.report import opening
    from tadpole.server.mock import MockScorer

    path = tmp_path / "sky.png"
    Image.fromarray(np.full((30, 40, 3), (255, 0, 255), np.uint8)).save(path)
    described = textures.sky_description(path)

    cfg = ActorConfig(env="humanoid-walk", sky=str(path), render_size=32, render_quality="fast",
                      learner="none", num_envs=1)  # fmt: skip
    actor = process.Actor(cfg, scorer=InProcessScorer(MockScorer()))
    try:
        assert actor.envs[0].sky == described
        assert np.abs(actor.envs[0].render()[:4].astype(int) - (255, 0, 255)).max() <= 2
    finally:
        actor._close_envs()
    run = dataclasses.replace(cfg, output=str(tmp_path / "eps.msgpack"), episodes=1, max_steps=2)
    capsys.readouterr()
    assert process.Actor(run, scorer=InProcessScorer(MockScorer())).run() == 0
    assert f"sky {described}, " in capsys.readouterr().out  # the actor's banner

    plan = make_plan(RunConfig(task="humanoid-walk", scorer="mock", sky=str(path)), cuda=False)
    assert plan.sky == described and dataclasses.asdict(plan)["sky"] == described  # run.json
    opening(plan, tmp_path / "run", seed_steps=0)
    assert f"sky: {described}\n" in capsys.readouterr().out  # tadpole run's banner
    argv = JobArgv(plan, tmp_path / "run").actor(0, "127.0.0.1:1", "127.0.0.1:2")
    assert argv[argv.index("--sky") + 1] == str(path.resolve())
    assert make_plan(RunConfig(task="humanoid-walk", scorer="mock"), cuda=False).sky == (
        textures.PROCEDURAL_SKY
    )
    with pytest.raises(ValueError, match="--sky is for the Humanoid and Dog scenes"):
        make_plan(RunConfig(task="cartpole-swingup", scorer="mock", sky=str(path)), cuda=False)
    with pytest.raises(ValueError, match="No such file"):
        make_plan(RunConfig(task="dog-walk", scorer="mock", sky=str(tmp_path / "no.png")))

    env = gym.make(gym_envs.task_id("humanoid-walk"), client=InProcessScorer(MockScorer()),
                   render_size=32, render_quality="fast", sky=str(path))  # fmt: skip
    try:
        assert env.unwrapped.sky == described
    finally:
        env.close()


def test_gt_reward_is_the_unchanged_suite_reward() -> None:
    from dm_control.suite import humanoid

    env = envs.make_env("humanoid-walk", render_size=32, render_quality="fast", action_repeat=1)
    reference = humanoid.Humanoid(move_speed=humanoid._WALK_SPEED, pure_state=False)
    try:
        env.reset()
        rewards = []
        for _ in range(10):
            _, reward, _, _, info = env.step(env.action_space.sample())
            assert info["gt_reward"] == reward
            assert isinstance(env.sim, envs.DmControlSim)
            assert info["gt_reward"] == pytest.approx(reference.get_reward(env.sim.env.physics))
            rewards.append(reward)
        assert "success" not in info and len(set(rewards)) > 1
    finally:
        env.close()


def test_render_views_stacks_the_requested_cameras() -> None:
    env = envs.make_env(
        "humanoid-stand", render_size=(24, 32), render_quality="fast", cameras=["front", 1, "side"]
    )
    try:
        env.reset()
        views = env.render_views()
        assert views.shape == (3, 24, 32, 3) and views.dtype == np.uint8
        np.testing.assert_array_equal(views[0], env.render())
        assert not np.array_equal(views[0], views[1])
    finally:
        env.close()


def test_render_quality_fast_turns_off_samples_shadows_and_reflections() -> None:
    fast = envs.make_env("humanoid-stand", render_size=32, render_quality="fast")
    paper = envs.make_env("humanoid-stand", render_size=32)
    try:
        assert fast.sim.model.vis.quality.offsamples == 0
        assert fast.sim.model.vis.quality.shadowsize == 0
        assert not np.any(fast.sim.model.mat_reflectance)
        assert paper.sim.model.vis.quality.shadowsize == 2048
        assert paper.sim.model.vis.quality.offsamples > 0
    finally:
        fast.close()
        paper.close()


# --- Meta-World ------------------------------------------------------------------------------


def test_metaworld_frame_is_the_right_way_up() -> None:
    env = envs.make_env("mw-door-open", render_size=96, render_quality="fast")
    try:
        env.reset()
        frame = env.render()
        unflipped = envs.FrameRenderer(env.sim.model, 96, 96, flipped=frozenset())
        raw = unflipped.render(env.sim.data, env.camera)
        unflipped.close()
    finally:
        env.close()
    assert frame.shape == (96, 96, 3) and frame.dtype == np.uint8
    np.testing.assert_array_equal(frame, raw[::-1])
    # Right way up, the top left of the frame is the plain grey backdrop behind the table, and
    # the bottom is busy (the wooden table top); upside down it is the other way round.
    assert frame[:10, :48].std(axis=(0, 1)).max() < 2  # one flat colour
    assert frame[-10:].std(axis=(0, 1)).min() > 15


AUTHORS_CORNER2_POS = (0.75, 0.075, 0.7)  # the authors move corner2 here, orientation kept


def _metaworld_placement(env: envs.TadpoleEnv) -> np.ndarray:
    """Returns the object and goal positions of the current Meta-World episode."""
    assert isinstance(env.sim, envs.MetaWorldSim)
    mw = env.sim.env
    return np.concatenate([mw._get_pos_objects(), mw._target_pos])


def test_metaworld_episode_has_200_steps_and_reports_success() -> None:
    env = envs.make_env("mw-drawer-close", seed=0, render_size=32, render_quality="fast")
    try:
        assert env.max_episode_steps == 200 and env.success_bonus == 2.0
        assert env.default_prompt == "closing a drawer"
        first, _ = env.reset()
        assert first.dtype == np.float32 and first.shape == env.observation_space.shape
        _, reward, _, _, info = env.step(env.action_space.sample())
        assert info["success"] in (0.0, 1.0) and info["gt_reward"] == reward
        steps, terminated, truncated = _rollout(env, seed=2)
        assert steps == 200 and env.sim_steps == 400 and truncated[-1] and not any(terminated)
    finally:
        env.close()


@pytest.mark.parametrize("name", ["mw-door-open", "mw-soccer"])
def test_metaworld_placement_is_new_at_every_reset_and_follows_the_seed(name: str) -> None:
    env = envs.make_env(name, seed=0, render_size=16, render_quality="fast")
    twin = envs.make_env(name, seed=0, render_size=16, render_quality="fast")
    other = envs.make_env(name, seed=1, render_size=16, render_quality="fast")
    try:
        placements, observations = [], []
        for _ in range(4):
            obs, _ = env.reset()
            placements.append(_metaworld_placement(env))
            observations.append(obs)
        for a, b in zip(placements, placements[1:], strict=False):
            assert np.abs(a - b).max() > 1e-3  # consecutive resets: another placement
        for placement, obs in zip(placements, observations, strict=True):
            twin_obs, _ = twin.reset()  # the same seed: the same sequence of placements
            np.testing.assert_array_equal(_metaworld_placement(twin), placement)
            np.testing.assert_array_equal(twin_obs, obs)
        other.reset()
        assert np.abs(_metaworld_placement(other) - placements[0]).max() > 1e-3
        other.reset(seed=0)  # re-seeding restarts the sequence
        np.testing.assert_array_equal(_metaworld_placement(other), placements[0])
    finally:
        env.close()
        twin.close()
        other.close()


def test_metaworld_frame_is_mujocos_render_from_corner2_at_the_authors_pose() -> None:
    import copy

    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    size = 64
    env = envs.make_env("mw-door-open", seed=3, render_size=size)  # paper quality
    stock = ALL_V3_ENVIRONMENTS["door-open-v3"]()  # Meta-World's own model, untouched
    try:
        env.reset()
        for _ in range(3):
            env.step(env.action_space.sample())
        frame = env.render()
        model, data = env.sim.model, env.sim.data
        corner2 = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "corner2")
        corner4 = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "corner4")
        assert env.camera == corner2
        np.testing.assert_array_equal(model.cam_quat[corner2], stock.model.cam_quat[corner2])
        # In Meta-World v3 the authors' pose is exactly corner4's.
        np.testing.assert_array_equal(stock.model.cam_pos[corner4], AUTHORS_CORNER2_POS)
        np.testing.assert_array_equal(stock.model.cam_quat[corner4], stock.model.cam_quat[corner2])

        def reference(cam_pos: np.ndarray, camera: str = "corner2") -> np.ndarray:
            """MuJoCo's own render of this state with corner2 at ``cam_pos``, flipped upright."""
            ref_model = copy.deepcopy(model)
            ref_model.cam_pos[corner2] = cam_pos
            ref_data = mujoco.MjData(ref_model)
            ref_data.qpos[:], ref_data.qvel[:] = data.qpos, data.qvel
            ref_data.mocap_pos[:], ref_data.mocap_quat[:] = data.mocap_pos, data.mocap_quat
            mujoco.mj_forward(ref_model, ref_data)
            with mujoco.Renderer(ref_model, size, size) as renderer:
                renderer.update_scene(ref_data, camera=camera)
                return renderer.render()[::-1]

        np.testing.assert_array_equal(frame, reference(np.array(AUTHORS_CORNER2_POS)))
        np.testing.assert_array_equal(frame, reference(stock.model.cam_pos[corner2], "corner4"))
        default_view = reference(stock.model.cam_pos[corner2])  # Meta-World's wide view
        assert np.abs(frame.astype(int) - default_view).mean() > 20
    finally:
        env.close()
        stock.close()


def test_task_noise_ranges_default_to_the_paper_and_can_be_set() -> None:
    for name in PAPER_TASKS:
        assert envs.task_spec(name).noise_range == (400, 500)
    assert envs.task_spec("cartpole-swingup").noise_range == (400, 500)
    env = envs.make_env("mw-lever-pull", render_size=16, render_quality="fast")
    custom = envs.make_env(
        "mw-lever-pull", render_size=16, render_quality="fast", noise_range=(500, 501)
    )
    try:
        assert env.noise_range == (400, 500) and custom.noise_range == (500, 501)
    finally:
        env.close()
        custom.close()
    for bad in [(500, 500), (-1, 10), (1.5, 3), (1, 2, 3)]:
        with pytest.raises(ValueError, match="noise_range"):
            envs.make_env("cartpole-swingup", noise_range=bad)  # type: ignore[arg-type]


def test_meta_world_noise_range_is_the_papers_and_the_readmes_is_one_flag(tmp_path) -> None:
    """The paper's U(400, 500) by default (Meta-World "reuses the setup" of the image tasks);
    the authors' README command (noise_level_base=500) is `--noise-range 500 600`, passed on to
    every actor and sent with every request."""

    from tadpole.actor.config import ActorConfig
    from tadpole.config import parse
    from tadpole.job.argv import JobArgv
    from tadpole.job.checks import check_config
    from tadpole.job.plan import RunConfig, make_plan

    assert envs.task_spec("mw-door-open").noise_range == (400, 500)
    default = make_plan(RunConfig(task="mw-door-open", scorer="mock"), cuda=False)
    assert "--noise-range" not in JobArgv(default, tmp_path).actor(0, "a:1", "b:2")
    config = RunConfig(task="mw-door-open", scorer="mock", noise_range=(500, 600))
    check_config(config)
    argv = JobArgv(make_plan(config, cuda=False), tmp_path).actor(0, "a:1", "b:2")
    at = argv.index("--noise-range")
    assert argv[at + 1 : at + 3] == ["500", "600"]
    actor = parse(ActorConfig, argv[argv.index("--env") :], prog="tadpole actor")
    assert actor.noise_range == (500, 600)
    with pytest.raises(ValueError, match="noise_range"):
        check_config(RunConfig(task="mw-door-open", noise_range=(600, 500)))


# --- plain dm_control suite tasks ------------------------------------------------------------


def test_plain_suite_task_matches_an_unmodified_twin() -> None:
    from dm_control import suite

    env = envs.make_env("cartpole-swingup", seed=3, render_quality="fast")
    twin = suite.load("cartpole", "swingup", task_kwargs={"random": 3})
    try:
        assert env.max_episode_steps == 500 and env.success_bonus == 0.0
        obs, _ = env.reset()
        twin_obs = twin.reset().observation
        np.testing.assert_allclose(obs, np.concatenate([v.ravel() for v in twin_obs.values()]))
        for _ in range(20):
            action = env.action_space.sample()
            obs, _, _, _, info = env.step(action)
            twin_reward = sum(twin.step(action).reward for _ in range(2))
            assert info["gt_reward"] == pytest.approx(twin_reward)
        frame = env.render()
        assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
    finally:
        env.close()
        twin.close()


@pytest.mark.parametrize("name", ["humanoid-stand", "mw-button-press", "cheetah-run"])
def test_gymnasium_env_checker_passes(name: str) -> None:
    from gymnasium.utils.env_checker import check_env

    env = envs.make_env(name, render_size=16, render_quality="fast")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # unbounded state Box; no registered spec
            check_env(env, skip_render_check=False)
    finally:
        env.close()


# --- textures and the GL backend --------------------------------------------------------------


def test_textures_are_green_grass_tiling_seamlessly_and_a_blue_sky(tmp_path) -> None:
    grass = textures.make_grass(size=128).astype(int)
    r, g, b = grass.mean(axis=(0, 1))
    assert g > r + 30 and g > b + 30
    inner = np.abs(np.diff(grass, axis=1)).mean()
    seam = np.abs(grass[:, 0] - grass[:, -1]).mean()  # wrapping around is like any other column
    assert seam < 1.5 * inner
    sky = textures.make_sky(face=16).astype(int)  # (48, 64, 3)
    top = sky[0:16, 16:32].reshape(-1, 3)  # the "U" face
    assert np.all(top[:, 2] >= top[:, 0]) and np.mean(top[:, 2] > top[:, 0] + 60) > 0.3
    assets = textures.texture_assets(tmp_path)
    assert set(assets) == {textures.GRASS_FILE, textures.SKY_FILE}
    assert (tmp_path / textures.GRASS_FILE).read_bytes() == assets[textures.GRASS_FILE]


def test_sky_has_clouds_a_bright_horizon_and_no_seams() -> None:
    face = 64
    sky = textures.make_sky(face=face).astype(float)  # (192, 256, 3)
    up = sky[0:face, face : 2 * face]  # the "U" face
    front = sky[face : 2 * face, face : 2 * face]  # "F"
    left = sky[face : 2 * face, 0:face]  # "L"
    white = (sky.min(axis=-1) > 200) & (np.ptp(sky, axis=-1) < 30)  # (rows, cols)
    upper = np.zeros_like(white)
    upper[0:face, face : 2 * face] = True
    upper[face : face + face // 2 - 2] = True  # the side faces above the horizon
    cover = white[upper].mean()
    assert 0.1 < cover < 0.7  # clouds, and open sky between them
    clear = ~white & upper  # the sky between the clouds: bright low, deep blue high
    luminance = sky.mean(axis=-1)
    near_horizon = clear.copy()
    near_horizon[: face + face // 2 - 6] = False
    zenith = np.zeros_like(clear)
    zenith[face // 2 - 8 : face // 2 + 8, face + face // 2 - 8 : face + face // 2 + 8] = True
    assert luminance[near_horizon].mean() > luminance[zenith & clear].mean() + 40
    below = sky[2 * face - face // 4 : 2 * face].reshape(-1, 3)  # under the horizon: ground
    assert np.all(below[:, 1] > below[:, 2])
    # One field over the sphere: the edge rows of touching faces agree like neighbouring rows.
    inner = np.abs(np.diff(front, axis=0)).mean()
    assert np.abs(up[-1] - front[0]).mean() < 2 * inner
    assert np.abs(left[:, -1] - front[:, 0]).mean() < 2 * inner


def test_gl_backend_keeps_the_users_choice_and_explains_failure(monkeypatch) -> None:
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert rendering.ensure_gl_backend() == "osmesa"
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.setattr(rendering, "_chosen", None)
    monkeypatch.setattr(rendering, "probe_gl_backend", lambda backend: f"no {backend} here")
    with pytest.warns(RuntimeWarning, match="imported before"):
        with pytest.raises(RuntimeError) as err:
            rendering.ensure_gl_backend()
    message = str(err.value)
    assert "MUJOCO_GL=egl: no egl here" in message and "MUJOCO_GL=osmesa" in message
    assert "libosmesa6" in message and "libegl1" in message
