"""The package as a user receives it: a built wheel, installed into a clean venv.

- No extras: `tadpole --help` and `tadpole score --server` work with no torch installed,
  against a real `tadpole serve --scorer mock` (started from the development venv).
- `[all]` (CPU torch 2.13.0 first): `tadpole run` from outside the source tree finds the
  toy model shipped inside the wheel and runs a few steps to its end.

The wheel is built from a copy of the working tree (the shared tree stays clean). pip installs
dependencies the usual way (its own cache and configured indexes); nothing else is cached.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest
from PIL import Image

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
SKIP = {".git", ".venv", "build", "dist", "runs", ".pytest_cache", ".mypy_cache", ".ruff_cache"}


def _ignore(folder: str, names: list[str]) -> set[str]:
    return {
        n
        for n in names
        if n in SKIP or n.endswith(".egg-info") or n == "__pycache__" or n.endswith(".pyc")
    }


def run(cmd: list[str], **kwargs) -> subprocess.CompletedProcess[str]:
    out = subprocess.run(cmd, capture_output=True, text=True, **kwargs)
    assert out.returncode == 0, (
        f"{cmd}\nstdout:\n{out.stdout[-4000:]}\nstderr:\n{out.stderr[-4000:]}"
    )
    return out


def readme_wheel() -> str:
    """The wheel the README's install section says `make wheel` builds (dist/...whl)."""
    import re

    (name,) = set(re.findall(r"dist/(tadpole_rl-[\w.]+-py3-none-any\.whl)", README.read_text()))
    return name


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """`make wheel`, as the README says, on a copy of the tree (pip builds it without the
    network here: --no-build-isolation, with this venv's setuptools and grpcio-tools)."""
    base = tmp_path_factory.mktemp("wheel")
    src = base / "src"
    shutil.copytree(ROOT, src, ignore=_ignore)
    for stub in src.glob("tadpole/protos/*_pb2*"):
        stub.unlink()  # generated at build time by setup.py, never shipped from the tree
    run(
        [
            "make",
            "-C",
            str(src),
            "wheel",
            f"PY={sys.executable}",
            "WHEEL_FLAGS=--no-build-isolation",
        ],
        timeout=600,
    )
    (whl,) = (src / "dist").glob("tadpole_rl-*.whl")
    assert whl.name == readme_wheel()  # the file the README tells users to install
    return whl


def make_venv(path: Path) -> Path:
    venv.EnvBuilder(with_pip=True, clear=True).create(path)
    return path / "bin"


@pytest.mark.timeout(900)
def test_the_wheel_holds_the_toy_model_and_the_generated_stubs(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for part in ("unet/config.json", "unet/diffusion_pytorch_model.safetensors", "tadpole.json"):
        assert f"tadpole/models/toy-cartpole/{part}" in names
    for stub in ("reward_pb2.py", "reward_pb2_grpc.py", "learner_pb2.py", "video_pb2.py"):
        assert f"tadpole/protos/{stub}" in names
    assert not any(n.startswith(("tests/", "docker/")) for n in names)


@pytest.mark.timeout(1200)  # a venv and pip installs: minutes on a loaded 2-core machine
def test_core_install_runs_the_client_cli_without_torch(wheel, tmp_path):
    bin_ = make_venv(tmp_path / "venv")
    run([str(bin_ / "pip"), "install", "-q", str(wheel)], timeout=600)
    probe = "import importlib.util as u; print([m for m in ('torch', 'diffusers', 'mujoco', " \
        "'gymnasium') if u.find_spec(m)])"  # fmt: skip
    assert run([str(bin_ / "python"), "-c", probe]).stdout.strip() == "[]"
    pick = (
        "from tadpole.job.plan import RunConfig as R, choose_scorer as c; print(c(R(), False)[1])"
    )
    toy = Path(run([str(bin_ / "python"), "-c", pick], cwd=tmp_path).stdout.strip())
    assert toy.is_relative_to(tmp_path / "venv")  # the wheel's copy of the shipped toy model
    assert (toy / "unet" / "diffusion_pytorch_model.safetensors").exists()
    served = (  # `tadpole serve --model toy-cartpole`'s settings, from the wheel
        "from tadpole.common.serve_config import ServeConfig as S; "
        "c = S(scorer='diffusion', model='toy-cartpole'); print(c.variant, c.negative_prompt)"
    )
    out = run([str(bin_ / "python"), "-c", served], cwd=tmp_path).stdout.strip()
    assert out == "contrastive a pole hanging down"
    for statement, extra in [
        ("from tadpole.client import TadpoleReward", "gym"),
        ("import tadpole.integrations.sb3", "sb3"),
        ("import tadpole.integrations.rllib", "rllib"),
        ("import tadpole.integrations.envs", "sim"),
    ]:  # no gymnasium, SB3 or Ray in this venv: one line each, with the command
        missing = subprocess.run(
            [str(bin_ / "python"), "-c", statement], capture_output=True, text=True, cwd=tmp_path
        )
        assert missing.returncode == 1
        last = missing.stderr.strip().splitlines()[-1]
        assert last.startswith("tadpole.common.extras.MissingExtra: "), missing.stderr
        assert f"needs the {extra!r} extra" in last and f"tadpole-rl[{extra}]" in last

    user = tmp_path / "user"  # outside the source tree, as a user would be
    user.mkdir()
    help_ = run([str(bin_ / "tadpole"), "--help"], cwd=user)
    assert "serve" in help_.stdout and "score" in help_.stdout
    run([str(bin_ / "tadpole"), "serve", "--help"], cwd=user)
    Image.new("RGB", (32, 24), (30, 160, 40)).save(user / "frame.png")

    port_file = tmp_path / "port"
    server = subprocess.Popen(  # the server from the development venv (it needs torch)
        [
            sys.executable,
            "-m",
            "tadpole",
            "serve",
            "--scorer",
            "mock",
            "--port",
            "0",
            "--port-file",
            str(port_file),
        ],  # fmt: skip
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert server.stdout is not None
        for line in server.stdout:  # ordered by the server's own SERVING line, not a sleep
            if "SERVING" in line:
                break
        else:
            pytest.fail(f"the server exited: {server.wait()}")
        port = int(port_file.read_text())
        remote = run(
            [
                str(bin_ / "tadpole"),
                "score",
                "frame.png",
                "--prompt",
                "a green field",
                "--server",
                f"127.0.0.1:{port}",
                "--seed",
                "3",
            ],  # fmt: skip
            cwd=user,
            timeout=120,
        )
    finally:
        server.terminate()
        server.wait(30)
    local = run(  # the same frame, prompt and seed in-process: the same reward
        [
            sys.executable,
            "-m",
            "tadpole",
            "score",
            "frame.png",
            "--prompt",
            "a green field",
            "--scorer",
            "mock",
            "--seed",
            "3",
        ],  # fmt: skip
        cwd=user,
    )
    assert remote.stdout.startswith("frame.png\treward=")
    assert remote.stdout == local.stdout


@pytest.mark.timeout(5400)  # torch, diffusers, MuJoCo, ... into a fresh venv, then a short run
def test_all_extras_run_finds_the_shipped_toy_model(wheel, tmp_path):
    bin_ = make_venv(tmp_path / "venv")
    run([str(bin_ / "pip"), "install", "-q", "torch==2.13.0"], timeout=2400)  # the CPU pin
    run([str(bin_ / "pip"), "install", "-q", f"{wheel}[all]"], timeout=2400)
    user = tmp_path / "user"
    user.mkdir()
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    env.pop("PYTHONPATH", None)
    out = run(
        [
            str(bin_ / "tadpole"),
            "run",
            "--steps",
            "40",
            "--episode-steps",
            "20",
            "--actors",
            "1",
            "--set",
            "seed_steps=20",
            "--no-progress",
            "--run-dir",
            "r",
        ],  # fmt: skip
        cwd=user,
        env=env,
        timeout=900,
    )
    site = run(  # from the user's folder: `python -c` puts the cwd on sys.path
        [str(bin_ / "python"), "-c", "import tadpole; print(tadpole.__file__)"], cwd=user
    ).stdout
    installed = Path(site.strip()).parent
    assert installed.is_relative_to(tmp_path / "venv")  # the wheel's copy, not the source tree
    toy = installed / "models" / "toy-cartpole"
    by_name = run(  # `--model toy-cartpole` from a wheel install: the packaged folder
        [
            str(bin_ / "python"),
            "-c",
            "from tadpole.server.models import resolve_model_dir as r; print(r('toy-cartpole'))",
        ],
        cwd=user,
    ).stdout.strip()
    assert Path(by_name) == toy
    assert f"tadpole run: scorer diffusion ({toy}): the project's toy cartpole model" in out.stdout
    assert (user / "r" / "metrics.csv").exists()
    assert "training and 1 evaluation episodes" in out.stdout
