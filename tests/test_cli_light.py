"""The client CLI works on the core install: no torch, diffusers, MuJoCo or gymnasium.

Each check runs `tadpole` in a fresh interpreter whose import system refuses those packages
(a `sys.meta_path` blocker stands in for a venv without the extras; the wheel test in
test_package.py checks a real one).
"""

from __future__ import annotations

import os
import re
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
    assert "Unrecognized options: --no-such-flag" in out.stderr
    assert "Traceback" not in out.stderr


@pytest.mark.parametrize(
    ("argv", "extra"),
    [
        (["serve", "--port", "0"], "server"),
        (["learn", "--run-dir", "unused"], "server"),
        (["run", "--scorer", "mock"], "sim"),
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


def _entries(help_text: str) -> list[str]:
    """Each option's entry in a --help text, joined to one line."""
    options = help_text.split("options:", 1)[-1]
    return [" ".join(e.split()) for e in re.split(r"\n  (?=-)", options) if e.strip()]


@pytest.mark.parametrize("command", ["serve", "score", "make-tiny-model", *DELEGATED])
def test_help_states_each_default_once(command):
    """No "(default: None)", and no "(default: X)" after a text that already says what the
    flag is when unset (`unset: ...`, `default: ...`)."""
    out = subprocess.run(
        [sys.executable, "-m", "tadpole", command, "--help"],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "COLUMNS": "200"},
    )
    assert out.returncode == 0, out.stderr
    for entry in _entries(out.stdout):
        assert "(default: None)" not in entry, entry
        stated = len(re.findall(r"\(default: ", entry))
        said = re.search(r"\bunset\b|\bdefault:", entry.replace("(default: ", ""))
        assert stated + bool(said) <= 1, entry


BENCH_HELP = """
import contextlib, io, json, sys
from tadpole.benchmarks import BENCHMARKS, run
texts = {}
for name in BENCHMARKS:
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        try:
            run(name, ["--help"])
        except SystemExit:
            pass
    texts[name] = buffer.getvalue()
print(json.dumps(texts))
"""


def test_every_bench_option_has_help():
    import json

    out = subprocess.run(
        [sys.executable, "-c", BENCH_HELP],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "COLUMNS": "200"},
    )
    assert out.returncode == 0, out.stderr
    for name, text in json.loads(out.stdout).items():
        assert "usage:" in text, name
        for entry in _entries(text):
            flag = entry.split(" ")[0]
            words = entry.split(" ")
            # "--flag METAVAR help...": an entry with help has words past the flag's metavars
            described = [w for w in words[1:] if not w.isupper() and not w.startswith("{")]
            assert described, f"tadpole bench {name}: {flag} has no help"


def in_pty(argv: list[str], columns: int = 0, cwd=None) -> tuple[int, str]:
    """Run `argv` on a pseudo-terminal of `columns` columns (0: what CI and some `docker exec
    -t` give), with no COLUMNS in the environment; its exit code and everything it wrote."""
    import fcntl
    import pty
    import select
    import struct
    import termios

    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 0, columns, 0, 0))
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    proc = subprocess.Popen(argv, stdin=slave, stdout=slave, stderr=slave, env=env, cwd=cwd)
    os.close(slave)
    out = b""
    try:
        while select.select([master], [], [], 120)[0]:
            try:
                chunk = os.read(master, 65536)
            except OSError:  # the child closed its end
                break
            if not chunk:
                break
            out += chunk
    finally:
        os.close(master)
    return proc.wait(120), out.decode(errors="replace")


@pytest.mark.parametrize(
    ("argv", "code", "expected"),
    [
        (["--help"], 0, "usage: tadpole"),
        (["serve", "--help"], 0, "--batch-invariant"),
        (["run", "--help"], 0, "--steps"),
        (["bench", "--help"], 0, "batching"),
        (["run", "--no-such-flag"], 2, "Unrecognized options: --no-such-flag"),
    ],
)
def test_the_cli_in_a_zero_column_terminal(argv, code, expected):
    """A terminal that reports no width gets the usual 80-column text, not one word a line."""
    got, out = in_pty([sys.executable, "-m", "tadpole", *argv])
    assert got == code, out
    assert expected in out
    lines = out.splitlines()
    assert max(len(line) for line in lines) <= 100, out
    words_alone = [line for line in lines if len(line.split()) == 1 and len(line) < 20]
    assert len(words_alone) < len(lines) / 4, out
