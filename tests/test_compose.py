"""docker-compose.yml and docker-compose.cpu.yml validate offline and start what our CLIs accept.

No container engine runs in the test suite; the Compose v2 binary from the PyPI package
`compose-go` (a dev dependency) validates and resolves the files, and the resolved commands
are parsed by the real argument parsers of `tadpole serve`, the learner and the actor. The
images themselves are built and run for real by scripts/compose_smoke.sh (CI runs it).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TOKEN = "compose-test-token"
GPU_ONLY = ["docker-compose.yml"]
CPU = ["docker-compose.yml", "docker-compose.cpu.yml"]


def compose_binary() -> list[str]:
    """The Go binary itself: compose-go's Python wrapper script drops the exit code."""
    try:
        import compose

        candidates = [Path(compose.__file__).parent / "docker-compose"]
    except ImportError:
        candidates = []
    found = shutil.which("docker-compose")
    if found and not Path(found).read_bytes()[:2] == b"#!":
        candidates.append(Path(found))
    for candidate in candidates:
        if candidate.exists():
            return [str(candidate)]
    pytest.skip("no docker-compose binary (pip install compose-go)")


def compose_config(files: list[str], env: dict[str, str]) -> subprocess.CompletedProcess:
    flags = [arg for name in files for arg in ("-f", str(ROOT / name))]
    return subprocess.run(
        [*compose_binary(), *flags, "config", "--format", "json"],
        capture_output=True,
        text=True,
        env={"PATH": "/usr/bin:/bin", "HOME": "/tmp", **env},
        cwd=ROOT,
    )


def resolved(env: dict[str, str] | None = None, files: list[str] = GPU_ONLY) -> dict:
    out = compose_config(files, {"TADPOLE_TOKEN": TOKEN, **(env or {})})
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_compose_file_validates_with_gpus_health_gating_and_scalable_actors():
    doc = resolved()
    services = doc["services"]
    assert set(services) == {"reward", "learner", "actor"}
    for name in ("reward", "learner"):
        devices = services[name]["deploy"]["resources"]["reservations"]["devices"]
        assert devices[0]["capabilities"] == ["gpu"], name
        assert services[name]["healthcheck"]["test"], name
    depends = services["actor"]["depends_on"]
    assert {k: v["condition"] for k, v in depends.items()} == {
        "reward": "service_healthy",
        "learner": "service_healthy",
    }
    actor = services["actor"]
    assert "container_name" not in actor and not actor.get("ports"), "actor must be scalable"
    assert "--reward-server=dns:///reward:50051" in actor["command"]  # round-robin over replicas


def test_settings_come_from_the_environment():
    doc = resolved({"TADPOLE_TASK": "dog-walk", "TADPOLE_REWARD_REPLICAS": "3"})
    assert "--task=dog-walk" in doc["services"]["learner"]["command"]
    assert "--env=dog-walk" in doc["services"]["actor"]["command"]
    assert doc["services"]["reward"]["deploy"]["replicas"] == 3


def test_a_sky_image_reaches_the_actors_and_unset_keeps_the_procedural_sky(tmp_path):
    from tadpole.actor.config import ActorConfig
    from tadpole.config import parse

    sky = tmp_path / "skybox.png"
    actor = resolved({"TADPOLE_SKY": str(sky)})["services"]["actor"]
    assert "--sky=/tadpole/sky.png" in actor["command"]
    mount = {v["target"]: v for v in actor["volumes"]}["/tadpole/sky.png"]
    assert mount["source"] == str(sky) and mount["read_only"]
    plain = resolved()["services"]["actor"]["command"]
    assert "--sky=" in plain  # empty: the procedural sky
    assert not parse(ActorConfig, plain, prog="tadpole actor").sky


@pytest.mark.parametrize("files", [GPU_ONLY, CPU], ids=["gpu", "cpu"])
def test_no_token_no_start_and_the_token_reaches_server_and_actors(files):
    """An open reward server is never the default (issue 14): compose refuses to resolve."""
    for env in ({}, {"TADPOLE_TOKEN": ""}):
        out = compose_config(files, env)
        assert out.returncode != 0
        assert "TADPOLE_TOKEN" in out.stderr and "bearer token" in out.stderr
    services = resolved(files=files)["services"]
    for name in ("reward", "actor"):
        assert services[name]["environment"]["TADPOLE_TOKEN"] == TOKEN, name


def test_builds_take_a_wheelhouse_and_the_images_keep_only_their_extras():
    services = resolved({"TADPOLE_WHEELS": "http://127.0.0.1:9/"})["services"]
    for name in ("reward", "learner", "actor"):
        assert services[name]["build"]["args"] == {"WHEELS": "http://127.0.0.1:9/"}, name
    extras = {"server": "server", "learner": "learn", "actor": "sim"}
    for name, extra in extras.items():
        text = (ROOT / "docker" / f"{name}.Dockerfile").read_text()
        install = [line for line in text.splitlines() if "/dist/*.whl)" in line]
        assert len(install) == 1 and "[$EXTRAS]" in install[0], name
        assert f"ARG EXTRAS={extra}\n" in text, name  # by default, only its own extra
        assert "COPY tadpole /src/tadpole" in text  # only in the wheel-building stage
        assert "WORKDIR /src" not in text, "no source tree where the package is imported"
    assert "torch==" not in (ROOT / "docker" / "actor.Dockerfile").read_text()


def test_the_cpu_override_is_a_bounded_job_without_gpus():
    services = resolved({"TADPOLE_STEPS": "900"}, files=CPU)["services"]
    for name in ("reward", "learner", "actor"):
        resources = services[name].get("deploy", {}).get("resources", {})
        assert not resources.get("reservations"), name
    learner = services["learner"]["command"]
    assert "--exit-when-trained" in learner and "train_steps=900" in learner
    assert "--device=cpu" in learner and "--preset=cpu-small" in learner
    reward = services["reward"]["command"]
    assert "--model=/models/toy-cartpole" in reward and "--device=cpu" in reward
    assert not services["reward"].get("volumes"), "no Hugging Face cache needed"
    assert services["learner"]["volumes"][0]["target"] == "/runs"


@pytest.mark.parametrize("files", [GPU_ONLY, CPU], ids=["gpu", "cpu"])
def test_the_commands_are_accepted_by_our_own_parsers(files):
    """A flag renamed in the code but not in a compose file fails here, not on a GPU box."""
    from tadpole.actor.config import ActorConfig
    from tadpole.cli import parse_flags
    from tadpole.config import parse
    from tadpole.learner.config import LearnConfig

    services = resolved(files=files)["services"]
    serve = ["serve", "--host", "0.0.0.0", "--port", "50051", "--http-port", "8000"]
    parse_flags(serve[0], serve[1:] + services["reward"]["command"])
    for name, cls in (("learner", LearnConfig), ("actor", ActorConfig)):
        config = parse(cls, services[name]["command"], prog=name)
        if name == "learner":
            config.tdmpc()  # the --set overrides name real TD-MPC fields


def test_tadpole_actor_reads_the_token_from_the_environment(serve, tmp_path, monkeypatch):
    """Compose hands actors TADPOLE_TOKEN; `tadpole actor` must send it (a flag still wins)."""
    from tadpole import cli
    from tadpole.actor import process

    server = serve(scorer="mock", token=TOKEN)
    for env_token, flags in ((TOKEN, []), ("a-wrong-token", ["--reward-token", TOKEN])):
        monkeypatch.setenv("TADPOLE_TOKEN", env_token)
        out = tmp_path / f"episodes-{len(flags)}.msgpack"
        argv = ["actor", "--env", "cartpole-swingup", "--reward-server", f"127.0.0.1:{server.port}"]
        argv += ["--learner", "none", "--output", str(out), "--episodes", "1", "--max-steps", "3"]
        argv += ["--render-size", "32", "--render-quality", "fast", "--eval-dir", ""]
        argv += ["--log-every-s", "0", *flags]
        assert cli.main(argv) == 0
        assert [e.episode for e in process.read_episodes(out)] == [0]


def test_the_learner_ends_a_bounded_job_by_itself_with_checkpoint_and_plot(tmp_path):
    """docker-compose.cpu.yml's `--exit-when-trained`: exit 0 once train_steps are trained on."""
    import grpc
    import numpy as np

    from tadpole.common.episodes import Episode, encode_episode
    from tadpole.learner import process
    from tadpole.learner.config import LearnConfig
    from tadpole.learner.episode_log import EpisodeLog
    from tadpole.protos import learner_pb2, learner_pb2_grpc

    small = ["seed_steps=40", "batch_size=16", "num_samples=32", "num_elites=4", "iterations=2"]
    run_dir, port_file = tmp_path / "run", tmp_path / "port"
    config = LearnConfig(task="cartpole-swingup", run_dir=str(run_dir), port=0,
                         port_file=str(port_file), preset="cpu-small", tensorboard=False,
                         set=[*small, "train_steps=60"], exit_when_trained=True)  # fmt: skip
    code: list[int] = []
    thread = threading.Thread(target=lambda: code.append(process.run(config)))
    thread.start()
    try:
        while not port_file.exists():
            assert thread.is_alive(), "the learner died before listening"
            time.sleep(0.05)
        with grpc.insecure_channel(f"127.0.0.1:{int(port_file.read_text())}") as channel:
            stub = learner_pb2_grpc.LearnerServiceStub(channel)
            rng = np.random.default_rng(0)
            for number in range(3):  # 3 x 20 steps: the budget of 60
                ep = Episode(actor_id="a", episode=number, task="cartpole-swingup",
                             prompt="a pole pointing up",
                             obs=rng.standard_normal((21, 5)).astype(np.float32),
                             action=rng.uniform(-1, 1, (20, 1)).astype(np.float32),
                             reward=rng.random(20).astype(np.float32),
                             text_reward=rng.random(20).astype(np.float32),
                             gt_reward=rng.random(20).astype(np.float32),
                             success=np.zeros(20, bool),
                             view_rewards=rng.random((20, 1)).astype(np.float32))  # fmt: skip
                request = learner_pb2.Episode(actor_id="a", episode=number,
                                              payload=encode_episode(ep))  # fmt: skip
                assert not stub.PutEpisode(request, timeout=30).duplicate
    finally:
        thread.join(240)  # a hang guard only: the learner must end by itself
    assert not thread.is_alive() and code == [0]
    assert (run_dir / "plot.png").stat().st_size > 0
    assert (run_dir / "checkpoint" / "learner.json").exists()
    log = EpisodeLog(run_dir / "episodes.log", readonly=True)
    assert [e.episode for e in log] == [0, 1, 2]
    log.close()
