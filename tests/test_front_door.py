"""A new user's mistakes: each gets one clear line on stderr and leaves nothing behind.

Real `tadpole` processes, run from an empty folder, as a user types them.
"""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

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
    assert out.stderr.count("model 'no/such-model' not found") == 1, out.stderr
    assert "hf download no/such-model" in out.stderr
    assert "Traceback" not in out.stderr
