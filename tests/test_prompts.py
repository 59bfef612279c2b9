"""The prompt lab: its sources (run folder, mp4 folder, recorded .npz), its figures against a
known answer, the command in-process and against a server, and the toy check (slow)."""

from __future__ import annotations

import csv
import subprocess
import sys

import numpy as np
import pytest

from tadpole.prompts import (
    LabEpisode,
    load_source,
    report,
    save_episodes,
    score_all,
)


def _episodes(n: int = 6, t: int = 5) -> list[LabEpisode]:
    rng = np.random.default_rng(0)
    return [
        LabEpisode(
            f"ep{i}",
            rng.integers(0, 256, (t, 16, 16, 3), dtype=np.uint8),
            gt_return=float(i),
            success=i >= n // 2,
        )
        for i in range(n)
    ]


def test_the_figures_against_a_reward_that_tracks_the_ground_truth_or_reverses_it():
    episodes = _episodes()
    by_gt = {ep.frames.tobytes()[:64]: ep.gt_return for ep in episodes}

    def score(frames, prompt, seeds):
        g = by_gt[frames.tobytes()[:64]]
        return np.full(len(frames), g if prompt == "good" else -g, np.float32)

    rows = {r["prompt"]: r for r in report(episodes, score_all(score, episodes, ["good", "bad"]))}
    assert rows["good"]["spearman_gt"] == pytest.approx(1.0)
    assert rows["good"]["auc_success"] == pytest.approx(1.0)
    assert rows["bad"]["spearman_gt"] == pytest.approx(-1.0)
    assert rows["bad"]["auc_success"] == pytest.approx(0.0)
    steps = np.repeat(np.arange(6.0), 5)
    assert rows["good"]["reward_mean"] == pytest.approx(steps.mean())
    assert rows["good"]["reward_std"] == pytest.approx(steps.std())


def test_without_ground_truth_or_with_one_outcome_the_figures_are_nan():
    episodes = [LabEpisode(e.name, e.frames) for e in _episodes()]
    rows = report(episodes, score_all(lambda f, p, s: np.ones(len(f)), episodes, ["p"]))
    assert np.isnan(rows[0]["spearman_gt"]) and np.isnan(rows[0]["auc_success"])
    all_failed = [LabEpisode(e.name, e.frames, e.gt_return, False) for e in _episodes()]
    rows = report(all_failed, score_all(lambda f, p, s: np.ones(len(f)), all_failed, ["p"]))
    assert np.isnan(rows[0]["auc_success"])


def test_every_prompt_sees_the_same_seeds():
    episodes, seen = _episodes(2, 3), []
    score_all(lambda f, p, s: seen.append((p, list(s))) or np.zeros(len(f)), episodes, ["a", "b"])
    assert [s for p, s in seen if p == "a"] == [s for p, s in seen if p == "b"]
    assert seen[0][1] == [0, 1, 2] and seen[1][1] == [100000, 100001, 100002]


def test_a_recorded_file_round_trips_and_a_foreign_one_is_refused(tmp_path):
    path = save_episodes(tmp_path / "eps.npz", _episodes())
    back = load_source(str(path), stride=2)
    assert [e.name for e in back] == [f"ep{i}" for i in range(6)]
    assert back[0].frames.shape == (3, 16, 16, 3)
    assert [e.success for e in back] == [False] * 3 + [True] * 3
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not a recorded episodes file"):
        load_source(str(tmp_path / "other.npz"))
    with pytest.raises(ValueError, match="no such"):
        load_source(str(tmp_path / "absent"))


def test_an_mp4_folder_and_a_run_folder(tmp_path):
    from tadpole.actor.video import write_mp4
    from tadpole.common.episodes import Episode
    from tadpole.learner.episode_log import EpisodeLog

    frames = np.zeros((4, 32, 32, 3), np.uint8)
    frames[:, 8:24, 8:24] = (200, 40, 40)
    write_mp4(tmp_path / "clips" / "a.mp4", frames, fps=10)
    [ep] = load_source(str(tmp_path / "clips"))
    assert ep.frames.shape == (4, 32, 32, 3) and ep.gt_return is None
    assert abs(int(ep.frames[0, 16, 16, 0]) - 200) < 12  # lossy, but the same picture
    run = tmp_path / "run"
    log = EpisodeLog(run / "episodes.log", fsync=False)
    for number, success in ((3, True), (7, False)):
        t = 4
        log.append(
            Episode(
                actor_id="actor-0",
                episode=number,
                task="cartpole-swingup",
                prompt="p",
                obs=np.zeros((t + 1, 2), np.float32),
                action=np.zeros((t, 1), np.float32),
                reward=np.zeros(t, np.float32),
                text_reward=np.zeros(t, np.float32),
                gt_reward=np.full(t, float(number), np.float32),
                success=np.array([False] * (t - 1) + [success]),
                view_rewards=np.zeros((t, 1), np.float32),
                eval=True,
            )
        )
        write_mp4(run / "videos" / f"actor-0-episode{number:06d}.mp4", frames, fps=10)
    log.close()
    got = load_source(str(run))
    assert [(e.name, e.gt_return, e.success) for e in got] == [
        ("actor-0-episode000003", 12.0, True),
        ("actor-0-episode000007", 28.0, False),
    ]


def _lab(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "tadpole", "prompts", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=600,
    )


def test_the_command_in_process_and_against_a_server_agree(serve, tmp_path):
    import os

    path = save_episodes(tmp_path / "eps.npz", _episodes(4, 3))
    root = os.getcwd()
    prompts = ["--prompt", "a pole pointing up", "--prompt", "a red apple"]
    here = _lab(str(path), *prompts, "--scorer", "mock", "--out", str(tmp_path / "a"), cwd=root)
    assert here.returncode == 0, here.stderr
    assert "frames scored" in here.stderr  # progress
    server = serve(scorer="mock")
    there = _lab(str(path), *prompts, "--server", f"127.0.0.1:{server.port}",
                 "--out", str(tmp_path / "b"), cwd=root)  # fmt: skip
    assert there.returncode == 0, there.stderr
    with open(tmp_path / "a" / "prompts.csv") as fa, open(tmp_path / "b" / "prompts.csv") as fb:
        a, b = list(csv.DictReader(fa)), list(csv.DictReader(fb))
    assert a == b and [r["prompt"] for r in a] == ["a pole pointing up", "a red apple"]
    assert (tmp_path / "a" / "prompts.png").stat().st_size > 0
    bad = _lab(str(tmp_path / "absent"), *prompts, "--scorer", "mock", cwd=root)
    assert bad.returncode == 2 and "no such" in bad.stderr


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_on_the_toy_model_the_tasks_prompt_ranks_the_toy_episodes_above_an_unrelated_one(tmp_path):
    from tadpole.prompts import local_score_fn, record_toy
    from tadpole.server.diffusion import DiffusionScorer

    episodes = load_source(str(record_toy(tmp_path / "toy.npz", seeds=2, steps=250)), stride=10)
    scorer = DiffusionScorer("tadpole/models/toy-cartpole", device="cpu", batch_invariant=False)
    prompts = ["a pole pointing up", "a red apple on a wooden table"]
    rows = report(episodes, score_all(local_score_fn(scorer), episodes, prompts))
    task, unrelated = rows  # measured: spearman 0.32 vs -0.84, AUC 0.90 vs 0.14 (stride 10)
    assert task["spearman_gt"] > unrelated["spearman_gt"]
    assert task["auc_success"] > max(0.5, unrelated["auc_success"])
