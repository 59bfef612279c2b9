"""Every example in README.md runs, as written, and prints what the README shows.

An example is the fenced block after a `<!-- example: NAME -->` comment; what it prints is the
next ```text block (before the next example or heading). The examples that call a server run
against one `tadpole serve --scorer mock --video-scorer mock` with the README's token; its
ports (50611, 8611 in the README) are swapped for free ones. `run-*` examples are whole jobs:
each line the README shows must be among the lines the job prints.
"""

from __future__ import annotations

import dataclasses
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
TOKEN = "my-secret-token"
GRPC, HTTP = "127.0.0.1:50611", "127.0.0.1:8611"

_EXAMPLE = re.compile(
    r"<!-- example: (?P<name>[\w-]+) -->\n```(?P<lang>\w+)\n(?P<code>.*?)\n```\n", re.S
)
_OUTPUT = re.compile(r"```text\n(?P<out>.*?)\n```\n", re.S)


def examples() -> dict[str, tuple[str, str, str | None]]:
    """NAME -> (language, code, expected output or None)."""
    text = README.read_text()
    found = {}
    for m in _EXAMPLE.finditer(text.replace("\r\n", "\n")):
        if m.group("code").count("```"):  # the lazy match ran into a later block
            raise AssertionError(f"example {m.group('name')} is not one fenced block")
        rest = text[m.end() :]
        stop = min(
            (i for i in (rest.find("<!-- example:"), rest.find("\n## ")) if i >= 0),
            default=len(rest),
        )
        out = _OUTPUT.search(rest[:stop])
        found[m.group("name")] = (m.group("lang"), m.group("code"), out and out.group("out"))
    return found


def _find(name: str) -> tuple[str, str, str | None]:
    return examples()[name]


def test_the_readme_names_its_examples():
    names = {"score-cli", "client", "gym", "gym-ids", "http", "video", "run-humanoid"}
    assert names | set(TRAINING) <= set(examples())
    for name, (_, _, out) in examples().items():
        assert out is not None, f"example {name} shows no output"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """The README's server, on free ports, ordered by its own SERVING line."""
    folder = tmp_path_factory.mktemp("readme-server")
    port_file = folder / "port"
    env = {**os.environ, "TADPOLE_TOKEN": TOKEN}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tadpole",
            "serve",
            "--scorer",
            "mock",
            "--video-scorer",
            "mock",
            "--port",
            "0",
            "--http-port",
            "0",
            "--port-file",
            str(port_file),
        ],  # fmt: skip
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    http = None
    assert proc.stdout is not None
    for line in proc.stdout:
        if m := re.search(r"HTTP on http://[\d.]+:(\d+)", line):
            http = int(m.group(1))
        if "SERVING" in line:
            break
    else:
        pytest.fail(f"the server exited with {proc.wait()}")
    assert http is not None
    yield {GRPC: f"127.0.0.1:{int(port_file.read_text())}", HTTP: f"127.0.0.1:{http}"}
    proc.terminate()
    proc.wait(30)


def run_example(
    code: str, lang: str, cwd: Path, swap: dict[str, str], token: str | None = TOKEN
) -> str:
    """Run an example as written (ports swapped); `token`: the TADPOLE_TOKEN it runs with."""
    for old, new in swap.items():
        code = code.replace(old, new)
    if lang == "bash":  # the harness, not the example: no background job outlives it
        code = "trap 'kill $(jobs -p) 2>/dev/null || true' EXIT\n" + code
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    env.pop("TADPOLE_TOKEN", None)
    if token is not None:
        env["TADPOLE_TOKEN"] = token
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env['PATH']}"  # python, tadpole
    cmd = (
        [sys.executable, "-c", code]
        if lang == "python"
        else ["bash", "-euo", "pipefail", "-c", code]
    )
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, env=env, timeout=900)
    assert out.returncode == 0, f"stdout:\n{out.stdout}\nstderr:\n{out.stderr}"
    return out.stdout


@pytest.mark.parametrize(
    "name", ["score-cli", "client", "gym", "gym-ids", "http", "video", "explain", "prompts", "clip"]
)
def test_an_example_prints_what_the_readme_shows(name, server, tmp_path):
    lang, code, expected = _find(name)
    assert expected is not None
    got = run_example(code, lang, tmp_path, server)
    assert got.strip() == expected.strip()


TRAINING = {"sb3": 256, "cleanrl": 512, "rllib": 200}
"""The examples that train (a few hundred env steps each, against the README's server), and
the env steps each asks for. Training is not deterministic across machines, so their printed
lines are compared with every number masked, and the env steps checked apart."""

_NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def masked(text: str) -> list[str]:
    return [_NUMBER.sub("#", line) for line in text.strip().splitlines()]


@pytest.mark.parametrize("name", ["sb3", "cleanrl", pytest.param("rllib", marks=pytest.mark.slow)])
@pytest.mark.timeout(900)
def test_a_training_example_prints_the_lines_the_readme_shows(name, server, tmp_path):
    lang, code, expected = _find(name)
    assert expected is not None
    script = "scripts/cleanrl_ppo.py"  # the example runs from a clone's root; tmp_path is not
    got = run_example(code, lang, tmp_path, {**server, script: str(ROOT / script)})
    assert masked(got) == masked(expected), got
    steps = [int(s) for s in re.findall(r"(\d+) env steps", got)]
    assert steps and steps[-1] >= TRAINING[name], got  # it trained for what it asked


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_the_parts_run_alone(tmp_path):
    lang, code, expected = _find("parts")
    assert expected is not None
    swap = {"50051": str(_free_port()), "50061": str(_free_port())}
    lines = run_example(code, lang, tmp_path, swap, token=None).splitlines()
    for line in expected.splitlines():
        assert line in lines, f"{line!r} not in:\n{lines}"
    output = re.search(r"--output (\S+)", code)  # the actor's episode file, as the README names it
    assert output is not None and (tmp_path / output.group(1)).exists()
    assert (tmp_path / "runs" / "by-hand" / "episodes.log").exists()


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_the_run_example_says_it_ends_within_seeding(tmp_path):
    lang, code, expected = _find("run-humanoid")
    assert expected is not None
    got = run_example(code, lang, tmp_path, {}, token=None)
    lines = got.splitlines()
    for line in expected.splitlines():
        assert line in lines, f"{line!r} not in:\n{got}"
    assert (tmp_path / "runs" / "humanoid-demo" / "metrics.csv").exists()


def _commands(text: str, program: str) -> list[list[str]]:
    """Every `PROGRAM ...` command in the README's bash blocks, as argv: a shell-like
    tokenizer over each block, so quoted strings may span lines; newlines, `&`, `&&`, `;`
    and pipes end a command, and `#` starts a comment."""
    import shlex

    found = []
    for block in re.findall(r"```bash\n(.*?)\n```", text, re.S):
        # a comment swallows its line's newline: double them, so one is left to end it
        source = block.replace("\\\n", " ").replace("\n", "\n\n")
        lexer = shlex.shlex(source, posix=True, punctuation_chars="|&;\n")
        lexer.whitespace, lexer.whitespace_split = " \t", True
        command: list[str] = []
        for token in [*lexer, "\n"]:
            if set(token) <= set("|&;\n"):  # a separator
                if command[:1] == [program]:
                    found.append(command[1:])
                command = []
            else:
                command.append(token)
    return found


def _parse(argv: list[str]) -> None:
    """Parse `tadpole ARGV` as the CLI does, without running it (SystemExit on a bad flag)."""
    from tadpole.cli import build_parser, parse_flags

    if argv and not argv[0].startswith("-"):
        parse_flags(argv[0], argv[1:])
    else:
        build_parser().parse_args(argv)


def test_every_tadpole_command_the_readme_shows_parses():
    """Every `tadpole ...` line in the README and docs/ (examples or not) names a real
    subcommand with flags it takes: a renamed flag cannot linger in the docs."""
    for doc in [README, *sorted((ROOT / "docs").glob("*.md"))]:
        commands = _commands(doc.read_text(), "tadpole")
        assert doc != README or len(commands) > 10
        for argv in commands:
            try:
                _parse(argv)
            except SystemExit as e:
                if e.code == 0 and "--help" in argv:  # help printed: the command exists
                    continue
                raise AssertionError(
                    f"{doc.name}: tadpole {' '.join(argv)}: refused ({e.code})"
                ) from None


def test_the_install_section_starts_with_a_command_that_works_from_a_clone():
    """No release on PyPI: the first command installs the clone; the wheel is `make wheel`'s
    (tests/test_package.py builds and installs it)."""
    import tomllib

    install = README.read_text().split("\n## Install\n", 1)[1].split("\n## ", 1)[0]
    first = re.search(r"```bash\n(.*?)\n```", install, re.S)
    assert first is not None
    assert first.group(1).split("#")[0].strip() == "pip install ."
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert "make wheel  " in install and f"dist/tadpole_rl-{version}-py3-none-any.whl" in install
    assert "wheel:" in (ROOT / "Makefile").read_text()
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    table = re.findall(r"^\| `([\w-]+)` \|", install, re.M)
    assert sorted(table) == sorted(extras)  # the table lists every extra, and only those


def test_the_batch_invariant_cost_is_one_figure_everywhere():
    """The CPU cost of --batch-invariant (measured by `tadpole bench real-arch`) reads the same
    in the docs, the module that implements it and `tadpole serve --help`."""
    from tadpole.common.serve_config import ServeConfig

    helps = {f.name: f.metadata.get("help", "") for f in dataclasses.fields(ServeConfig)}
    sources = {
        "docs/reward.md": (ROOT / "docs" / "reward.md").read_text(),
        "tadpole/server/invariant.py": (ROOT / "tadpole" / "server" / "invariant.py").read_text(),
        "serve --help": helps["batch_invariant"],
    }
    figure = r"(\d\.\d+-\d\.\d+)x (?:s/frame )?in float32 and (\d\.\d+-\d\.\d+)x in bfloat16"
    found = {name: re.findall(figure, " ".join(text.split())) for name, text in sources.items()}
    assert all(len(f) == 1 for f in found.values()), found  # each says it once
    assert len({f[0] for f in found.values()}) == 1, found  # and the same


def test_the_readme_goes_install_commands_endpoint_job_docker_ray():
    """A newcomer's order: install; the two commands; calling the endpoint from your own code;
    the main job; Docker; Ray."""
    headings = re.findall(r"^## (.+)$", README.read_text(), re.M)
    order = ["Install", "Two commands", "Calling the reward endpoint", "The main job", "Docker",
             "On a cluster"]  # fmt: skip
    found = [next(i for i, h in enumerate(headings) if h.startswith(o)) for o in order]
    assert found == sorted(found), headings
