"""`tadpole prompts SOURCE --prompt A --prompt B ...`: the prompt lab. Which prompt should I use?

It scores every frame of a set of episodes against each prompt and reports, per prompt:

- `spearman_gt`: Spearman rank correlation of the episodes' text return (the sum of their
  per-step rewards) with their ground-truth return, where the episodes have one;
- `auc_success`: AUC of successful against failed episodes by text return, where there is a
  success signal with both outcomes (1 perfect, 0.5 chance);
- the mean and spread (std) of the per-step reward, and of the text return.

SOURCE is one of:

- a run folder (`tadpole run`'s RUN_DIR): its evaluation videos (videos/*.mp4), each matched by
  name (`<actor>-episode<N>.mp4`) to its episode in episodes.log for the ground-truth return and
  success (the last step's, the paper's rule);
- a folder of mp4 files: frames only (no ground truth: mean and spread only);
- a recorded episodes file (.npz, `save_episodes`): `frames_<i>` (T, H, W, 3) uint8 per episode,
  and optional `gt_return` (E,) float and `success` (E,) bool. `--record-toy FILE` writes the
  toy domain's held-out evaluation episodes in this form (`tadpole.toy.policies`: the scripted
  policies on cartpole-swingup, whose true order of merit is known).

It writes prompts.csv and prompts.png to --out and prints the table. It scores on a running
server (`--server`) or in this process (`--scorer mock`, `--model DIR`, or `--scorer clip
--model DIR`; without batch invariance, which ranks do not need). Frame i of episode e gets
seed `seed + 100000 e + i` whatever the prompt, so the prompts see the same noise. Progress
goes to stderr.
"""

from __future__ import annotations

import argparse
import csv
import math
import re
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

VIDEO_NAME = re.compile(r"^(?P<actor>.+)-episode(?P<episode>\d+)\.mp4$")
"""An evaluation video's name, as the actor writes it."""

CHUNK_FRAMES = 64
"""Frames per scoring call in-process (a server client splits by the server's limits)."""

UPRIGHT_COS = math.cos(math.radians(25.0))
"""A toy episode succeeds when its pole ends within 25 degrees of upright."""


@dataclass(frozen=True)
class LabEpisode:
    """One episode to score: its frames and what is known of how good it was."""

    name: str
    frames: np.ndarray
    """(T, H, W, 3) uint8."""
    gt_return: float | None = None
    success: bool | None = None


def build_parser() -> argparse.ArgumentParser:
    """The `tadpole prompts` parser (imports nothing heavy)."""
    from tadpole.config import ArgumentParser

    p = ArgumentParser(
        prog="tadpole prompts",
        description="Score recorded episodes against several prompts: per prompt, Spearman of "
        "text vs ground-truth return, AUC of successful vs failed episodes, reward mean and "
        "spread; writes prompts.csv and prompts.png.",
    )
    p.add_argument("source", nargs="?", help="run folder, folder of mp4 files, or episodes .npz")
    p.add_argument("--prompt", action="append", default=[], help="a prompt (repeat: several)")
    p.add_argument("--server", help="score on a running server at HOST:PORT")
    p.add_argument("--scorer", choices=["mock", "diffusion", "clip"], help="score in-process")
    p.add_argument("--model", help="model folder or Hub id for --scorer diffusion or clip")
    p.add_argument("--out", default="prompts-lab", help="folder for prompts.csv, prompts.png")
    p.add_argument("--stride", type=int, default=1, help="score every k-th frame (default 1)")
    p.add_argument("--seed", type=int, default=0, help="base of the frames' seeds")
    p.add_argument("--device", default="auto", help="device in-process (default: auto)")
    p.add_argument("--timeout", type=float, default=120.0, help="seconds per server request")
    p.add_argument("--token", help="bearer token for --server (default: $TADPOLE_TOKEN)")
    p.add_argument("--tls-ca", help="connect to --server over TLS, verified against this CA file")
    p.add_argument(
        "--record-toy",
        metavar="FILE",
        help="write the toy domain's held-out evaluation episodes to FILE (.npz) and exit",
    )
    p.add_argument(
        "--toy-seeds", type=int, default=2, help="--record-toy: episodes per scripted policy"
    )
    p.add_argument("--toy-steps", type=int, default=120, help="--record-toy: steps per episode")
    return p


# --- sources -------------------------------------------------------------------------------


def read_mp4(path: Path) -> np.ndarray:
    """(T, H, W, 3) uint8 frames of an mp4 (imageio-ffmpeg's ffmpeg)."""
    from imageio_ffmpeg import read_frames

    gen = read_frames(str(path))
    meta = next(gen)
    w, h = meta["size"]
    frames = [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in gen]
    if not frames:
        raise ValueError(f"{path}: no frames")
    return np.stack(frames)


def save_episodes(path: str | Path, episodes: list[LabEpisode]) -> Path:
    """Write episodes as a recorded episodes file (.npz; no pickled objects)."""
    arrays: dict[str, np.ndarray] = {f"frames_{i}": e.frames for i, e in enumerate(episodes)}
    arrays["names"] = np.array([e.name for e in episodes])
    if all(e.gt_return is not None for e in episodes):
        arrays["gt_return"] = np.array([e.gt_return for e in episodes], np.float64)
    if all(e.success is not None for e in episodes):
        arrays["success"] = np.array([e.success for e in episodes], bool)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)  # type: ignore[arg-type]
    return path


def load_npz(path: Path) -> list[LabEpisode]:
    """A recorded episodes file's episodes (ValueError naming what is wrong)."""
    with np.load(path, allow_pickle=False) as data:
        keys = sorted((k for k in data.files if k.startswith("frames_")), key=_index)
        if not keys:
            raise ValueError(f"{path}: no frames_<i> arrays: not a recorded episodes file")
        gt = data["gt_return"] if "gt_return" in data.files else None
        ok = data["success"] if "success" in data.files else None
        names = data["names"] if "names" in data.files else None
        out = []
        for i, key in enumerate(keys):
            frames = data[key]
            if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
                raise ValueError(f"{path}: {key} must be (T, H, W, 3) uint8, got {frames.shape}")
            out.append(
                LabEpisode(
                    str(names[i]) if names is not None else key,
                    frames,
                    None if gt is None else float(gt[i]),
                    None if ok is None else bool(ok[i]),
                )
            )
    return out


def _index(key: str) -> int:
    tail = key.removeprefix("frames_")
    return int(tail) if tail.isdigit() else 1 << 30


def load_run(run_dir: Path) -> list[LabEpisode]:
    """A run folder's evaluation videos, with ground truth from its episodes.log."""
    from tadpole.learner.episode_log import EpisodeLog

    log = EpisodeLog(run_dir / "episodes.log", readonly=True)
    try:
        known = {(ep.actor_id, ep.episode): ep for ep in log}
    finally:
        log.close()
    out = []
    for video in sorted((run_dir / "videos").glob("*.mp4")):
        m = VIDEO_NAME.match(video.name)
        ep = known.get((m["actor"], int(m["episode"]))) if m else None
        gt = None if ep is None else ep.gt_return
        success = None if ep is None or not ep.success.size else bool(ep.success[-1])
        out.append(LabEpisode(video.stem, read_mp4(video), gt, success))
    if not out:
        raise ValueError(f"{run_dir} has no evaluation videos (videos/*.mp4) to score")
    return out


def load_source(source: str, stride: int = 1) -> list[LabEpisode]:
    """The episodes of a SOURCE (module doc), every `stride`-th frame kept."""
    path = Path(source)
    if not path.exists():
        raise ValueError(f"no such run folder, mp4 folder or episodes file: {source}")
    if path.is_dir() and (path / "episodes.log").exists():
        episodes = load_run(path)
    elif path.is_dir():
        videos = sorted(path.glob("*.mp4"))
        if not videos:
            raise ValueError(f"{path} holds neither episodes.log nor mp4 files")
        episodes = [LabEpisode(v.stem, read_mp4(v)) for v in videos]
    elif path.suffix == ".npz":
        episodes = load_npz(path)
    else:
        raise ValueError(f"{path} is not a run folder, an mp4 folder or an episodes .npz file")
    return [LabEpisode(e.name, e.frames[::stride], e.gt_return, e.success) for e in episodes]


def record_toy(path: str | Path, *, seeds: int = 2, steps: int = 120, seed: int = 0) -> Path:
    """The toy domain's held-out evaluation episodes (the scripted cartpole policies, each run
    `seeds` times on cartpole-swingup), with their task return and success, as an .npz."""
    from tadpole.actor.envs import make_env
    from tadpole.toy.policies import POLICIES, make_policy

    env = make_env("cartpole-swingup", seed=seed, render_size=(64, 64), render_quality="fast")
    episodes = []
    try:
        for k in range(seeds):
            for i, name in enumerate(POLICIES):
                s = seed + 1000 * k + i
                policy = make_policy(name, s)
                obs, _ = env.reset(seed=s)
                frames, ret = [], 0.0
                for _ in range(steps):
                    obs, reward, terminated, truncated, _ = env.step(
                        np.array([policy(obs)], np.float32)
                    )
                    frames.append(env.render())
                    ret += float(reward)
                    if terminated or truncated:
                        break
                upright = float(obs[1]) > UPRIGHT_COS  # obs: [x, cos(angle), sin(angle), ...]
                episodes.append(LabEpisode(f"{name}-{k}", np.stack(frames), ret, upright))
    finally:
        env.close()
    return save_episodes(path, episodes)


# --- scoring -------------------------------------------------------------------------------

ScoreFn = Callable[[np.ndarray, str, np.ndarray], np.ndarray]
"""(frames (T, H, W, 3), prompt, seeds (T,)) -> rewards (T,)."""


def local_score_fn(scorer: Any) -> ScoreFn:
    """Score in this process, in calls of at most CHUNK_FRAMES frames."""
    from tadpole.server.scorer import ScoreJob

    def score(frames: np.ndarray, prompt: str, seeds: np.ndarray) -> np.ndarray:
        parts = []
        for start in range(0, len(frames), CHUNK_FRAMES):
            cut = slice(start, start + CHUNK_FRAMES)
            parts.append(scorer.score([ScoreJob(frames[cut], prompt, seeds[cut])])[0].reward)
        return np.concatenate(parts)

    return score


def client_score_fn(client: Any) -> ScoreFn:
    """Score on a server through a RewardClient (it splits by the server's limits)."""

    def score(frames: np.ndarray, prompt: str, seeds: np.ndarray) -> np.ndarray:
        return client.score(frames, prompt, [int(s) for s in seeds]).rewards

    return score


def score_all(
    score: ScoreFn,
    episodes: list[LabEpisode],
    prompts: list[str],
    *,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> dict[str, list[np.ndarray]]:
    """Per prompt, each episode's per-step rewards (same seeds for every prompt)."""
    total = len(prompts) * sum(len(e.frames) for e in episodes)
    done, last = 0, 0.0
    out: dict[str, list[np.ndarray]] = {}
    for p, prompt in enumerate(prompts):
        rows = []
        for e, ep in enumerate(episodes):
            seeds = np.arange(len(ep.frames), dtype=np.uint64) + np.uint64(seed + 100_000 * e)
            rows.append(np.asarray(score(ep.frames, prompt, seeds), np.float64))
            done += len(ep.frames)
            now = time.monotonic()
            if progress is not None and (now - last > 2.0 or done == total):
                last = now
                progress(
                    f"prompt {p + 1}/{len(prompts)}, episode {e + 1}/{len(episodes)}: "
                    f"{done}/{total} frames scored"
                )
        out[prompt] = rows
    return out


# --- the report ----------------------------------------------------------------------------

COLUMNS = (
    "prompt",
    "episodes",
    "frames",
    "reward_mean",
    "reward_std",
    "text_return_mean",
    "text_return_std",
    "spearman_gt",
    "auc_success",
)


def report(episodes: list[LabEpisode], rewards: dict[str, list[np.ndarray]]) -> list[dict]:
    """One row per prompt (COLUMNS); nan where the episodes carry no such signal."""
    from tadpole.toy.metrics import auc, spearman

    gt = [e.gt_return for e in episodes]
    ok = [e.success for e in episodes]
    rows = []
    for prompt, per_episode in rewards.items():
        steps = np.concatenate(per_episode)
        returns = np.array([r.sum() for r in per_episode])
        rho = float("nan")
        if len(episodes) > 1 and all(g is not None for g in gt):
            rho = spearman(returns, np.array(gt, np.float64))
        area = float("nan")
        if all(s is not None for s in ok) and 0 < sum(bool(s) for s in ok) < len(ok):
            mask = np.array(ok, bool)
            area = auc(returns[mask], returns[~mask])
        rows.append(
            {
                "prompt": prompt,
                "episodes": len(episodes),
                "frames": int(len(steps)),
                "reward_mean": float(steps.mean()),
                "reward_std": float(steps.std()),
                "text_return_mean": float(returns.mean()),
                "text_return_std": float(returns.std()),
                "spearman_gt": rho,
                "auc_success": area,
            }
        )
    return rows


def write_csv(rows: list[dict], path: Path) -> Path:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow(
                {k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()}
            )
    return path


def plot(
    episodes: list[LabEpisode], rewards: dict[str, list[np.ndarray]], rows: list[dict], path: Path
) -> Path:
    """prompts.png: per prompt, text return against ground-truth return (or by episode), and
    the Spearman / AUC figures in the legend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    has_gt = all(e.gt_return is not None for e in episodes)
    x = np.array([e.gt_return for e in episodes]) if has_gt else np.arange(len(episodes))
    for row in rows:
        returns = np.array([r.sum() for r in rewards[row["prompt"]]])
        label = f"{row['prompt']} (rho {row['spearman_gt']:.2f}, AUC {row['auc_success']:.2f})"
        ax.scatter(x, returns, label=label, alpha=0.8)
    ax.set_xlabel("ground-truth return" if has_gt else "episode")
    ax.set_ylabel("text return (sum of rewards)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("prompt lab")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def format_table(rows: list[dict]) -> str:
    """The report as aligned text, one line per prompt."""
    width = max(len("prompt"), *(len(r["prompt"]) for r in rows))
    head = f"{'prompt':<{width}}  episodes  reward_mean  reward_std  spearman_gt  auc_success"
    lines = [head]
    for r in rows:
        lines.append(
            f"{r['prompt']:<{width}}  {r['episodes']:>8}  {r['reward_mean']:>11.4f}  "
            f"{r['reward_std']:>10.4f}  {r['spearman_gt']:>11.3f}  {r['auc_success']:>11.3f}"
        )
    return "\n".join(lines)


# --- the command ---------------------------------------------------------------------------


def _fail(message: str) -> int:
    print(f"tadpole prompts: {message}", file=sys.stderr)
    return 2


def _progress(line: str) -> None:
    print(f"tadpole prompts: {line}", file=sys.stderr, flush=True)


def _local_scorer(args: argparse.Namespace) -> Any:
    from tadpole.server.models import check_device_dtype, offline

    offline()
    if args.scorer == "mock":
        from tadpole.server.mock import MockScorer

        return MockScorer()
    if not args.model:
        raise ValueError(f"--scorer {args.scorer} needs --model DIR")
    check_device_dtype(args.device, "auto")
    # batch invariance off: the lab ranks prompts; the last bits of a reward do not matter
    if args.scorer == "clip":
        from tadpole.server.clip import ClipScorer

        return ClipScorer(args.model, device=args.device, batch_invariant=False)
    from tadpole.server.diffusion import DiffusionScorer

    return DiffusionScorer(args.model, device=args.device, batch_invariant=False)


def run(args: argparse.Namespace) -> int:
    """Record toy episodes, or score a source against the prompts and write the report."""
    if args.record_toy:
        path = record_toy(args.record_toy, seeds=args.toy_seeds, steps=args.toy_steps)
        print(f"tadpole prompts: wrote {args.toy_seeds} x 5 toy evaluation episodes to {path}")
        return 0
    if not args.source or not args.prompt:
        return _fail("give a SOURCE and at least one --prompt (or --record-toy FILE)")
    if (args.server is None) == (args.scorer is None):
        return _fail("give exactly one of --server HOST:PORT or --scorer mock|diffusion|clip")
    if args.stride < 1:
        return _fail(f"--stride must be at least 1, got {args.stride}")
    try:  # videos are read before any gRPC channel exists (ffmpeg is a child process)
        episodes = load_source(args.source, args.stride)
    except (ValueError, OSError) as e:
        return _fail(str(e))
    close: Callable[[], None] = lambda: None  # noqa: E731
    if args.server:
        from tadpole.client import client_from_flags

        client = client_from_flags(
            args.server, token=args.token, tls_ca=args.tls_ca, timeout_s=args.timeout
        )
        score, close = client_score_fn(client), client.close
    else:
        from tadpole.server.models import ModelNotFoundError

        try:
            score = local_score_fn(_local_scorer(args))
        except (ModelNotFoundError, ValueError) as e:
            return _fail(str(e))
    try:
        rewards = score_all(score, episodes, args.prompt, seed=args.seed, progress=_progress)
    except Exception as e:  # grpc.RpcError and scorer refusals: one line
        details = getattr(e, "details", None)
        return _fail(details() if callable(details) else f"{type(e).__name__}: {e}")
    finally:
        close()
    rows = report(episodes, rewards)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out / "prompts.csv")
    plot(episodes, rewards, rows, out / "prompts.png")
    print(format_table(rows))
    print(f"wrote {out / 'prompts.csv'} and {out / 'prompts.png'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
