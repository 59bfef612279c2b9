"""`--explain-videos`: a real `tadpole actor` process, scored by an in-process mock reward
server, writes beside its plain evaluation videos (unchanged) explained/ ones whose frames
carry `tadpole explain`'s strip (one Explain request per frame). `tadpole run` passes the flag
to its actors."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tadpole.actor.config import ActorConfig
from tadpole.job.argv import JobArgv
from tadpole.job.checks import check_config
from tadpole.job.plan import RunConfig, make_plan

TASK = "cartpole-swingup"
STEPS = 3  # agent steps of the evaluation episode
SIZE = 32  # rendered frame side
STRIP = 64  # the mock scorer's resolution: the strip's panels are 64 x 64


def eval_videos(address: str, out: Path, *flags: str) -> dict[str, np.ndarray]:
    """The (T, H, W, 3) frames of the eval videos a real `tadpole actor` writes to `out`, by
    path relative to it."""
    import imageio.v3 as iio

    argv = [sys.executable, "-m", "tadpole", "actor", "--env", TASK, "--reward-server", address,
            "--learner", "none", "--eval-only", "--episodes", "1", "--max-steps", str(STEPS),
            "--render-size", str(SIZE), "--render-quality", "fast", "--eval-dir", str(out),
            "--log-every-s", "0", "--reward-timeout-s", "10", *flags]  # fmt: skip
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    done = subprocess.run(argv, capture_output=True, text=True, timeout=120, env=env)
    assert done.returncode == 0, done.stdout + done.stderr
    videos = sorted(out.rglob("*.mp4"))
    assert all(str(v) in done.stdout for v in videos), done.stdout
    return {str(v.relative_to(out)): iio.imread(v) for v in videos}


@pytest.mark.slow  # two real actor processes: about 30 s
def test_eval_videos_carry_the_explanation_strip_only_when_asked(serve, tmp_path, monkeypatch):
    monkeypatch.setenv("IMAGEIO_FFMPEG_NO_PREVENT_SIGINT", "1")
    server = serve(scorer="mock")
    address = f"127.0.0.1:{server.port}"
    (plain,) = eval_videos(address, tmp_path / "plain").values()
    asked = eval_videos(address, tmp_path / "asked", "--explain-videos")
    name = "actor-0-episode000000.mp4"
    assert sorted(asked) == [name, f"explained/{name}"]
    np.testing.assert_array_equal(asked[name], plain)  # the scored video is as without the flag
    explained = asked[f"explained/{name}"]
    assert plain.shape == (STEPS + 1, SIZE, SIZE, 3)
    # the frame, then 5 panels (input, noised, cond, uncond, difference) with two label bands
    assert explained.shape == (STEPS + 1, STRIP + 28, SIZE + 5 * STRIP, 3)
    left = explained[:, :SIZE, :SIZE].astype(float)
    assert np.abs(left - plain.astype(float)).mean() < 6.0  # the same frames (H.264 is lossy)
    strip = explained[:, :, SIZE:].astype(float)  # (T, h, 5R, 3)
    panels = strip[:, 14 : 14 + STRIP]  # below the names band
    assert panels.std() > 20.0 and (panels < 200).mean() > 0.2  # pictures, not a white page
    band = strip[:, 14 + STRIP :]  # the mock's "SYNTHETIC" line, in red
    assert (band[..., 0] - band[..., 1]).max() > 60.0


def test_the_flag_is_checked_and_tadpole_run_passes_it_to_its_actors(tmp_path):
    with pytest.raises(ValueError, match="explain_videos needs eval videos"):
        ActorConfig(env=TASK, explain_videos=True, video=True)
    with pytest.raises(ValueError, match="explain_videos needs eval videos"):
        ActorConfig(env=TASK, explain_videos=True, eval_dir="")
    with pytest.raises(ValueError, match="not with --video"):
        check_config(RunConfig(scorer="mock", video=True, explain_videos=True))
    for flag, want in ((False, False), (True, True)):
        plan = make_plan(RunConfig(scorer="mock", explain_videos=flag), cuda=False)
        argv = JobArgv(plan, tmp_path).actor(0, "127.0.0.1:1", "127.0.0.1:2")
        assert ("--explain-videos" in argv) is want
