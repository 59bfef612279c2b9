"""A new user's mistakes: each gets one clear line on stderr and leaves nothing behind.

Real `tadpole` processes, run from an empty folder, as a user types them.
"""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image


def tadpole(*argv: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "tadpole", *argv],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=240,
    )


def one_line(out: subprocess.CompletedProcess[str]) -> str:
    assert "Traceback" not in out.stderr, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    return lines[0]


def test_run_with_an_unknown_task_is_refused_before_anything_starts(tmp_path):
    out = tadpole("run", "--task", "humanoid-stnd", cwd=tmp_path)
    assert out.returncode == 2
    assert one_line(out).startswith(
        "tadpole run: unknown task 'humanoid-stnd'; did you mean humanoid-stand"
    )
    assert list(tmp_path.iterdir()) == []  # no run folder, no logs
    assert out.stdout == ""  # nothing started, nothing said about weights


REFUSED = [
    (["--task", "no-such-task"], "unknown task 'no-such-task'; choose from humanoid-stand, "),
    (["--variant", "paperr"], "unknown reward variant 'paperr'; did you mean paper?"),
    (["--prompt", " "], "--prompt is empty"),
    (["--negative-prompt", ""], "--negative-prompt is empty"),
    (
        ["--task", "walker-walk", "--variant", "contrastive"],
        "--variant contrastive needs --negative-prompt",
    ),
    (["--model", "no-such-folder"], "model folder "),
    (["--set", "nonsense=1"], "bad TD-MPC override 'nonsense=1'"),
]


@pytest.mark.parametrize(("argv", "expected"), REFUSED)
def test_run_refuses_bad_settings_in_one_line(argv, expected, tmp_path, monkeypatch, capsys):
    """In-process (`tadpole.job.run.main`) to keep the suite short; the test above is the same
    check through a real `tadpole` process."""
    from tadpole.job import run as runner

    monkeypatch.chdir(tmp_path)
    assert runner.main(argv) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err.startswith(f"tadpole run: {expected}")
    assert err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []


def test_run_with_a_bad_choice_says_so_in_one_line(tmp_path):
    out = tadpole("run", "--scorer", "mocky", cwd=tmp_path)
    assert out.returncode == 2
    assert one_line(out).startswith("tadpole run: argument --scorer: invalid choice: 'mocky'")


def test_score_says_at_once_that_nothing_answers(tmp_path):
    Image.new("RGB", (8, 8)).save(tmp_path / "frame.png")
    with socket.socket() as s:  # bound, never listening: connections are refused
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        out = tadpole(
            "score",
            "frame.png",
            "--prompt",
            "x",
            "--server",
            f"127.0.0.1:{port}",
            "--connect-timeout",
            "1",
            cwd=tmp_path,
        )
    assert out.returncode == 1
    assert one_line(out) == (
        f"tadpole score: nothing answers at 127.0.0.1:{port} (no connection in 1 s); "
        "is `tadpole serve` running there?"
    )


@pytest.mark.parametrize(
    ("name", "content", "expected"),
    [
        ("missing.png", None, "tadpole score: no such image file: missing.png"),
        ("notes.png", b"not an image", "tadpole score: notes.png is not an image PIL can read"),
    ],
)
def test_score_with_a_bad_image_file_says_so_in_one_line(tmp_path, name, content, expected):
    if content is not None:
        (tmp_path / name).write_bytes(content)
    out = tadpole("score", name, "--prompt", "x", "--scorer", "mock", cwd=tmp_path)
    assert out.returncode == 2
    assert one_line(out).startswith(expected)


def test_serve_with_a_missing_model_says_so_once_and_how_to_get_it(tmp_path):
    out = tadpole(
        "serve", "--scorer", "diffusion", "--model", "no/such-model", "--port", "0", cwd=tmp_path
    )
    assert out.returncode == 2
    assert "listening" not in out.stdout + out.stderr  # refused before it says it listens
    assert out.stderr.count("model 'no/such-model' not found") == 1, out.stderr
    assert "hf download no/such-model" in out.stderr
    assert "Traceback" not in out.stderr


def test_serve_finds_the_shipped_toy_model_by_name_and_defaults_to_its_contrastive_reward(
    tmp_path,
):
    """`--model toy-cartpole` is the packaged model (from any folder), and with no --variant it
    is served with the variant that carries signal on it: contrastive against its negative."""
    from tadpole.client import RewardClient

    port_file = tmp_path / "port"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tadpole",
            "serve",
            "--scorer",
            "diffusion",
            "--model",
            "toy-cartpole",
            "--port",
            "0",
            "--port-file",
            str(port_file),
        ],  # fmt: skip
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=tmp_path,
    )
    try:
        assert proc.stdout is not None
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if "SERVING" in line:
                break
        else:
            pytest.fail(f"serve exited with {proc.wait()}:\n{''.join(lines)}")
        with RewardClient(f"127.0.0.1:{int(port_file.read_text())}") as client:
            info = client.info()
            frames = np.zeros((1, 64, 64, 3), np.uint8)
            result = client.score(frames, "a pole pointing up", seeds=[0])
    finally:
        proc.terminate()
        proc.wait(60)
    assert info.variant == "contrastive"
    assert info.negative_prompt == "a pole hanging down"
    assert result.rec_negative.size == 1  # scored against the negative prompt


@pytest.mark.parametrize(
    ("kwargs", "variant", "negative"),
    [
        ({"scorer": "diffusion", "model": "toy-cartpole"}, "contrastive", "a pole hanging down"),
        ({"scorer": "diffusion", "model": "toy-cartpole", "variant": "paper"}, "paper", None),
        ({"scorer": "diffusion", "model": "some/model"}, "paper", None),
        ({"scorer": "mock"}, "paper", None),
    ],
)
def test_the_served_default_variant_is_the_models_own_unless_asked(kwargs, variant, negative):
    from tadpole.common.serve_config import ServeConfig

    config = ServeConfig(**kwargs)
    assert (config.variant, config.negative_prompt) == (variant, negative)


def test_run_with_the_toy_model_by_name_plans_its_contrastive_reward():
    from tadpole.job.checks import check_config
    from tadpole.job.plan import RunConfig, make_plan
    from tadpole.models import TOY_CARTPOLE

    for model in ("toy-cartpole", str(TOY_CARTPOLE)):  # by name or by folder: not refused
        check_config(RunConfig(model=model))
    plan = make_plan(RunConfig(model="toy-cartpole"), cuda=False)
    assert plan.model == str(TOY_CARTPOLE)
    assert (plan.variant, plan.negative_prompt) == ("contrastive", "a pole hanging down")


def test_a_model_name_that_is_nothing_says_what_exists(tmp_path, monkeypatch):
    from tadpole.server.models import ModelNotFoundError, resolve_model_dir

    monkeypatch.chdir(tmp_path)
    with pytest.raises(ModelNotFoundError, match=r"a shipped model \(toy-cartpole\)"):
        resolve_model_dir("toy-cartpol")


def test_run_notes_prompt_words_the_toy_model_never_saw(tmp_path, capsys):
    """A misspelt prompt for the toy model is not refused (its sentence encoder takes any
    text) but noted before the job starts, naming the word; a correct one gets no note."""
    from tadpole.job import report
    from tadpole.job.plan import RunConfig, make_plan

    for prompt, noted in [("a pole pointng up", True), ("a pole pointing up", False)]:
        plan = make_plan(RunConfig(prompt=prompt), cuda=False)
        report.opening(plan, tmp_path / "r", seed_steps=1000)
        lines = capsys.readouterr().out.splitlines()
        notes = [line for line in lines if "never saw" in line]
        assert len(notes) == noted, lines
        if noted:
            assert notes[0].startswith("tadpole run: note: the toy model never saw 'pointng'")


@pytest.mark.slow  # three processes load the toy model
def test_score_with_the_toy_model_notes_an_unseen_word_and_scores_contrastively(tmp_path):
    Image.new("RGB", (64, 64), (200, 200, 200)).save(tmp_path / "frame.png")
    argv = ["score", "frame.png", "--model", "toy-cartpole", "--seed", "0", "--prompt"]
    misspelt = tadpole(*argv, "a pole pointng up", cwd=tmp_path)
    assert misspelt.returncode == 0, misspelt.stderr
    assert one_line(misspelt).startswith("tadpole score: note: the toy model never saw 'pointng'")
    right = tadpole(*argv, "a pole pointing up", cwd=tmp_path)
    paper = tadpole(*argv, "a pole pointing up", "--variant", "paper", cwd=tmp_path)
    assert right.returncode == 0 and right.stderr == "", right.stderr
    assert right.stdout.startswith("frame.png\treward=")
    assert right.stdout != paper.stdout  # the default is the contrastive reward, not the paper's


BLOCK_AND_RUN = """
import sys
class Blocker:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] == {module!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}} (blocked)", name=name)
sys.meta_path.insert(0, Blocker())
from tadpole.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.parametrize("module", ["matplotlib", "tqdm"])
def test_run_without_the_learn_extra_says_so_before_it_starts(module, tmp_path):
    """The run's plot (matplotlib) and bar (tqdm) are asked for before any process starts,
    not after the training (where the plot once failed, the job done)."""
    out = subprocess.run(
        [sys.executable, "-c", BLOCK_AND_RUN.format(module=module), "run", "--scorer", "mock"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=240,
    )
    assert out.returncode == 2, out.stdout + out.stderr
    assert one_line(out) == (
        f"tadpole run: needs the 'learn' extra ({module} is not installed): "
        "pip install 'tadpole-rl[learn]' (from a clone: pip install '.[learn]')"
    )
    assert out.stdout == "" and list(tmp_path.iterdir()) == []
