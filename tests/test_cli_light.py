"""The client CLI works on the core install: no torch, diffusers, MuJoCo or gymnasium.

Each check runs `tadpole` in a fresh interpreter whose import system refuses those packages
(a `sys.meta_path` blocker stands in for a venv without the extras; the wheel test in
test_package.py checks a real one).
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from tadpole.cli import DELEGATED

BLOCKED = ("torch", "diffusers", "transformers", "mujoco", "dm_control", "metaworld", "gymnasium")

RUNNER = f"""
import sys
BLOCKED = {BLOCKED!r}
class Blocker:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {{name!r}} (blocked)", name=name)
        return None
sys.meta_path.insert(0, Blocker())
from tadpole.cli import main
try:
    code = main(sys.argv[1:])
except SystemExit as e:
    code = e.code
loaded = sorted(m for m in sys.modules if m.partition(".")[0] in BLOCKED)
print("LOADED", loaded)
sys.exit(code)
"""


def light(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", RUNNER, *argv], capture_output=True, text=True, timeout=120
    )


def test_the_blocker_really_blocks():
    """The check below can fail: importing the server's scoring code is refused."""
    out = subprocess.run(
        [sys.executable, "-c", RUNNER.replace("from tadpole.cli import main", "import torch")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode != 0
    assert "No module named 'torch' (blocked)" in out.stderr


SUBCOMMANDS = ["serve", "score", "make-tiny-model", "bench", *DELEGATED]


@pytest.mark.parametrize("argv", [["--help"]] + [[c, "--help"] for c in SUBCOMMANDS])
def test_help_of_every_subcommand_needs_no_extra(argv):
    out = light(*argv)
    assert out.returncode == 0, out.stderr
    assert "usage:" in out.stdout
    assert "LOADED []" in out.stdout


def test_a_bad_flag_is_refused_without_importing_the_heavy_module():
    out = light("learn", "--no-such-flag")
    assert out.returncode == 2
    assert "unrecognized arguments: --no-such-flag" in out.stderr
    assert "Traceback" not in out.stderr


@pytest.mark.parametrize(
    ("argv", "extra"),
    [
        (["serve", "--port", "0"], "server"),
        (["learn", "--run-dir", "unused"], "server"),
    ],
)
def test_a_command_whose_extra_is_missing_says_which_to_install(argv, extra, tmp_path):
    out = subprocess.run(
        [sys.executable, "-c", RUNNER, *argv],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert out.returncode == 2
    assert f"pip install 'tadpole-rl[{extra}]'" in out.stderr
    assert "Traceback" not in out.stderr
    assert out.stderr.count("\n") == 1
    assert list(tmp_path.iterdir()) == []
