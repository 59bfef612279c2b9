"""docker-compose.yml validates offline and starts what our own CLIs accept.

No container engine runs here; the Compose v2 binary from the PyPI package `compose-go`
(a dev dependency) validates and resolves the file, and the resolved commands are parsed by
the real argument parsers of `tadpole serve`, the learner and the actor.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def compose_binary() -> list[str]:
    for candidate in (
        Path(sys.executable).parent / "docker-compose",
        shutil.which("docker-compose"),
    ):
        if candidate and Path(candidate).exists():
            return [str(candidate)]
    pytest.skip("no docker-compose binary (pip install compose-go)")


def resolved(env: dict[str, str] | None = None) -> dict:
    out = subprocess.run(
        [*compose_binary(), "-f", str(ROOT / "docker-compose.yml"), "config", "--format", "json"],
        capture_output=True,
        text=True,
        check=True,
        env={"PATH": "/usr/bin:/bin", "HOME": "/tmp", **(env or {})},
        cwd=ROOT,
    )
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


def test_the_commands_are_accepted_by_our_own_parsers():
    """A flag renamed in the code but not in the compose file fails here, not on a GPU box."""
    from tadpole.actor.config import ActorConfig
    from tadpole.cli import build_parser
    from tadpole.config import add_arguments
    from tadpole.learner.process import LearnConfig

    services = resolved()["services"]
    serve = ["serve", "--host", "0.0.0.0", "--port", "50051", "--http-port", "8000"]
    build_parser().parse_args(serve + services["reward"]["command"])
    for name, cls in (("learner", LearnConfig), ("actor", ActorConfig)):
        import argparse

        parser = argparse.ArgumentParser(exit_on_error=False)
        add_arguments(parser, cls)
        parser.parse_args(services[name]["command"])
