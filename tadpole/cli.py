"""The `tadpole` command: one entry point with subcommands."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path

from tadpole.config import ArgumentParser, parse


class _BadImage(ValueError):
    """An image file that is missing or not an image (one line, no traceback)."""


def _load_image(path: str):
    import numpy as np
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"), dtype=np.uint8)
    except FileNotFoundError:
        raise _BadImage(f"no such image file: {path}") from None
    except IsADirectoryError:
        raise _BadImage(f"{path} is a folder, not an image file") from None
    except (UnidentifiedImageError, OSError) as e:
        raise _BadImage(f"{path} is not an image PIL can read ({e})") from None


def _score(args: argparse.Namespace) -> int:
    import numpy as np

    if sum(x is not None for x in (args.server, args.model)) + (args.scorer == "mock") != 1:
        print(
            "tadpole score: give exactly one of --server HOST:PORT, --model DIR or --scorer mock",
            file=sys.stderr,
        )
        return 2
    try:
        images = [_load_image(p) for p in args.images]
    except _BadImage as e:
        print(f"tadpole score: {e}", file=sys.stderr)
        return 2
    seeds = [args.seed + i for i in range(len(images))]
    if args.server:
        import grpc

        from tadpole.client import client_from_flags

        try:
            client = client_from_flags(
                args.server, token=args.token, tls_ca=args.tls_ca, timeout_s=args.timeout
            )
        except ValueError as e:
            print(f"tadpole score: {e}", file=sys.stderr)
            return 2
        with client:
            try:  # a connection first, with a short timeout: silence means nothing is there
                grpc.channel_ready_future(client.channel).result(timeout=args.connect_timeout)
            except grpc.FutureTimeoutError:
                tls = " over TLS" if args.tls_ca else ""
                print(
                    f"tadpole score: nothing answers at {args.server}{tls} (no connection in "
                    f"{args.connect_timeout:g} s); is `tadpole serve` running there?",
                    file=sys.stderr,
                )
                return 1
            try:
                client.wait_ready(args.timeout)
                results = [
                    client.score(
                        im,
                        args.prompt,
                        [s],
                        noise_samples=args.noise_samples,
                        variant=args.variant or "",
                        negative_prompt=args.negative_prompt or "",
                    )
                    for im, s in zip(images, seeds, strict=True)
                ]
            except TimeoutError as e:
                print(f"tadpole score: {args.server}: {e}", file=sys.stderr)
                return 1
            except grpc.RpcError as e:
                print(
                    f"tadpole score: {args.server} answered {e.code().name}: {e.details()}",
                    file=sys.stderr,
                )
                return 1
        rows = [(r.rewards[0], r.align[0], r.rec[0]) for r in results]
    else:
        from tadpole.server.models import ModelNotFoundError, offline
        from tadpole.server.scorer import ScoreJob

        offline()
        try:
            scorer = _local_scorer(args)
            check_prompt = getattr(scorer, "check_prompt", None)  # refused, never cut
            for prompt in (args.prompt, args.negative_prompt):
                if check_prompt is not None and prompt:
                    check_prompt(prompt)
        except (ModelNotFoundError, ValueError) as e:  # also a bad --dtype/--device
            print(f"tadpole score: {e}", file=sys.stderr)
            return 2
        from tadpole.models import default_variant, prompt_note

        variant, negative = default_variant(args.model)  # the toy's: contrastive
        if args.variant:
            variant, negative = args.variant, None  # argparse's choices: a RewardVariant
        negative = args.negative_prompt or negative
        if note := prompt_note(args.model, args.prompt, negative):  # a misspelt word
            print(f"tadpole score: {note}", file=sys.stderr)
        try:
            jobs = [
                ScoreJob(
                    im[None],
                    args.prompt,
                    np.array([s], np.uint64),
                    noise_samples=max(1, args.noise_samples),
                    variant=variant,  # type: ignore[arg-type]
                    negative_prompt=negative,
                )
                for im, s in zip(images, seeds, strict=True)
            ]
        except ValueError as e:  # e.g. contrastive without a negative prompt
            print(f"tadpole score: {e}", file=sys.stderr)
            return 2
        terms = scorer.score(jobs)
        rows = [(t.reward[0], t.align[0], t.rec[0]) for t in terms]
    for path, (reward, align, rec) in zip(args.images, rows, strict=True):
        print(f"{path}\treward={reward:.6f}\talign={align:.6g}\trec={rec:.6g}")
    return 0


def _local_scorer(args: argparse.Namespace):
    if args.scorer == "mock":
        from tadpole.server.mock import MockScorer

        return MockScorer()
    from tadpole.server.diffusion import DiffusionScorer
    from tadpole.server.models import check_device_dtype

    check_device_dtype(args.device, args.dtype)  # one clear line before any weights load
    return DiffusionScorer(
        args.model, device=args.device, dtype=args.dtype, weights_variant=args.weights_variant
    )


def _make_tiny_model(args: argparse.Namespace) -> int:
    from tadpole.server.models import offline
    from tadpole.server.tiny import make_tiny_model

    offline()
    if args.clip:
        from tadpole.server.clip import make_tiny_clip

        out = make_tiny_clip(args.dir, seed=args.seed)
        print(f"wrote a tiny random-weight CLIP (transformers) to {out}")
        return 0
    if args.video:
        from tadpole.server.video import make_tiny_video_model

        out = make_tiny_video_model(args.dir, resolution=args.resolution, seed=args.seed)
        print(f"wrote a tiny random-weight AnimateDiff pipeline ({args.resolution}px) to {out}")
        return 0
    out = make_tiny_model(
        args.dir,
        resolution=args.resolution,
        prediction_type=args.prediction_type,
        seed=args.seed,
        size=args.size,
        variant="fp16" if args.fp16 else None,
    )
    print(
        f"wrote a {args.size} random-weight SD pipeline ({args.resolution}px, "
        f"{args.prediction_type}{', fp16-variant files only' if args.fp16 else ''}) to {out}"
    )
    return 0


def _bench(args: argparse.Namespace) -> int:
    from tadpole.benchmarks import run

    return run(args.name, args.rest)


DELEGATED = {
    "serve": (
        "tadpole.server.entry",
        "tadpole.common.serve_config:ServeConfig",
        "run the gRPC reward server",
    ),
    "run": (
        "tadpole.job.run",
        "tadpole.job.plan:RunConfig",
        "run it all locally: reward server(s), learner and actors",
    ),
    "actor": (
        "tadpole.actor.process",
        "tadpole.actor.config:ActorConfig",
        "step environments, score their frames, ship episodes",
    ),
    "learn": (
        "tadpole.learner.process",
        "tadpole.learner.config:LearnConfig",
        "the TD-MPC learner serving LearnerService",
    ),
    "train-toy-model": (
        "tadpole.toy.train",
        "tadpole.toy.config:TrainToyConfig",
        "train the toy cartpole text-to-image model",
    ),
    "explain": (
        "tadpole.explain",
        "tadpole.explain:build_parser",
        "PNG strips of what a frame's reward compares, per noise level",
    ),
    "prompts": (
        "tadpole.prompts",
        "tadpole.prompts:build_parser",
        "the prompt lab: score recorded episodes against several prompts",
    ),
    "eval-reward": (
        "tadpole.toy.evaluate",
        "tadpole.toy.config:EvalRewardConfig",
        "semantic report of a reward model on held-out frames",
    ),
}
"""Subcommands whose module parses its own flags: (module with `main(argv)`, its flags as a
light `module:name` that imports no torch, diffusers, MuJoCo or gymnasium: a config dataclass,
or a tool command's `build_parser`; summary)."""


def _missing_extra(command: str, e: ModuleNotFoundError) -> int:
    """One line naming the extra to install, for a subcommand whose extra is missing."""
    from tadpole.common.extras import EXTRAS, hint

    top = (e.name or "").partition(".")[0]
    extra = "sim" if top == "gymnasium" else EXTRAS.get(top)  # the CLI's envs need all of sim
    line = hint(top, extra, f"tadpole {command}") if extra else None
    if line is None:
        raise e
    print(line, file=sys.stderr)
    return 2


def parse_flags(command: str, rest: list[str]) -> object:
    """The parsed flags of `tadpole COMMAND REST` (a config, or a tool command's namespace),
    importing nothing heavy; SystemExit on --help or a bad flag, as the command itself."""
    if command not in DELEGATED:
        return build_parser().parse_args([command, *rest])
    flags_module, _, flags_name = DELEGATED[command][1].partition(":")
    import importlib

    flags = getattr(importlib.import_module(flags_module), flags_name)
    if isinstance(flags, type) and dataclasses.is_dataclass(flags):
        return parse(flags, rest, prog=f"tadpole {command}")
    return flags().parse_args(rest)


def _command_index(argv: list[str]) -> int | None:
    """Where the subcommand is: the first token that is not a global option or its value."""
    i = 0
    while i < len(argv):
        token = argv[i]
        if token == "--log-level":
            i += 2
        elif token.startswith("-"):
            i += 1
        else:
            return i
    return None


def build_parser() -> argparse.ArgumentParser:
    """The `tadpole` parser; builds with the core install alone (no torch, MuJoCo, ...)."""
    parser = ArgumentParser(
        prog="tadpole",
        description="TADPoLe: dense RL rewards from frozen text-to-image and text-to-video "
        "diffusion models.",
    )
    parser.add_argument("--log-level", default="WARNING", help="Python logging level")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("score", help="score image files against a prompt, one line each")
    p.add_argument("images", nargs="+", help="image files (PNG, JPEG, ...)")
    p.add_argument("--prompt", required=True, help="text prompt, e.g. 'a person standing'")
    p.add_argument("--server", help="score on a running server at HOST:PORT")
    p.add_argument("--model", help="score in this process with a diffusers folder or Hub id")
    p.add_argument("--scorer", choices=["mock"], help="score in-process with the mock scorer")
    p.add_argument("--device", default="auto", help="device for --model (default: auto)")
    p.add_argument(
        "--dtype",
        default="auto",
        choices=["auto", "float32", "bfloat16", "float16"],
        help="dtype for --model, as `tadpole serve --dtype` (auto: float16 on GPU, float32 "
        "on CPU; bfloat16 is 2-5x faster on a CPU)",
    )
    p.add_argument(
        "--weights-variant",
        default="auto",
        choices=["auto", "default", "fp16"],
        help="weight files of --model: auto (plain, else an fp16-only snapshot, upcast to "
        "--dtype), default or fp16",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the first image; +1 per image")
    p.add_argument(
        "--noise-samples",
        type=int,
        default=0,
        help="noise draws averaged per frame (0: server default)",
    )
    p.add_argument(
        "--variant",
        choices=["paper", "rec", "contrastive"],
        help="reward variant (default: the server's; in-process: the model's own, contrastive "
        "against 'a pole hanging down' for toy-cartpole, else paper)",
    )
    p.add_argument("--negative-prompt", help="the contrastive variant's negative prompt")
    p.add_argument(
        "--timeout",
        type=float,
        default=60.0,
        help="seconds per request, and for the server to finish loading its model",
    )
    p.add_argument(
        "--connect-timeout",
        type=float,
        default=5.0,
        help="seconds to wait for a connection to --server before saying nothing answers",
    )
    p.add_argument("--token", help="bearer token for --server (default: $TADPOLE_TOKEN)")
    p.add_argument("--tls-ca", help="connect to --server over TLS, verified against this CA file")
    p.set_defaults(fn=_score)

    p = sub.add_parser(
        "make-tiny-model", help="write a tiny random-weight SD pipeline for offline tests"
    )
    p.add_argument("dir", help="output folder")
    p.add_argument("--resolution", type=int, default=64, help="input pixels per side")
    p.add_argument(
        "--prediction-type", default="epsilon", choices=["epsilon", "v_prediction", "sample"]
    )
    p.add_argument("--seed", type=int, default=0, help="weight initialisation seed")
    p.add_argument("--video", action="store_true", help="write a tiny AnimateDiff pipeline instead")
    p.add_argument(
        "--clip", action="store_true", help="write a tiny CLIP for `--scorer clip` instead"
    )
    p.add_argument(
        "--size",
        default="tiny",
        choices=["tiny", "real-width"],
        help="tiny (narrow, fast) or real-width (SD 2.1's layer widths, one layer per block: "
        "shows what only real sizes show, e.g. batch invariance)",
    )
    p.add_argument(
        "--fp16", action="store_true", help="save only *.fp16.safetensors, as SD downloads do"
    )
    p.set_defaults(fn=_make_tiny_model)

    for name, (_, _, summary) in DELEGATED.items():
        sub.add_parser(name, help=summary, add_help=False)

    from tadpole.benchmarks import BENCHMARKS  # names only: no benchmark is imported

    p = sub.add_parser("bench", help="run a benchmark and print its figures")
    p.add_argument(
        "name",
        help=" | ".join([*BENCHMARKS, "all"]),
    )
    p.add_argument("rest", nargs=argparse.REMAINDER, help="benchmark options (see --help)")
    p.set_defaults(fn=_bench)

    p = sub.add_parser(
        "scale", help="change the number of actors of a running `tadpole run --ray` job"
    )
    p.add_argument("run_dir", help="the job's run folder")
    p.add_argument("--actors", type=int, required=True, help="actors the job should run")
    p.set_defaults(fn=_scale)
    return parser


def _scale(args: argparse.Namespace) -> int:
    """Write the target into the run folder; the job's driver applies it within seconds."""
    import json

    run_dir = Path(args.run_dir)
    if not (run_dir / "run.json").exists():
        print(f"tadpole scale: {run_dir} is not a run folder (no run.json)", file=sys.stderr)
        return 2
    if args.actors < 0:
        print("tadpole scale: --actors must be >= 0", file=sys.stderr)
        return 2
    tmp = run_dir / "scale.json.tmp"
    tmp.write_text(json.dumps({"actors": args.actors}) + "\n")
    tmp.replace(run_dir / "scale.json")
    print(f"tadpole scale: asked {run_dir} for {args.actors} actors")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    at = _command_index(argv)
    if at is not None and argv[at] in DELEGATED:  # no server imports: actors install light
        front = argparse.ArgumentParser(prog="tadpole")
        front.add_argument("--log-level", default="WARNING")
        _logging(front.parse_args(argv[:at]).log_level)
        import importlib

        module_name = DELEGATED[argv[at]][0]
        rest = argv[at + 1 :]
        # --help and bad flags are answered here, before the heavy module is imported
        # (each module reads its own environment, e.g. $TADPOLE_TOKEN, at its entry point)
        parse_flags(argv[at], rest)
        try:  # a missing extra, at import or inside (serve imports torch as it starts)
            return int(importlib.import_module(module_name).main(rest) or 0)
        except ModuleNotFoundError as e:
            return _missing_extra(argv[at], e)
    args = build_parser().parse_args(argv)
    _logging(args.log_level)
    try:
        return int(args.fn(args) or 0)
    except ModuleNotFoundError as e:
        return _missing_extra(args.command, e)


def _logging(level: str) -> None:
    logging.basicConfig(
        level=level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )


if __name__ == "__main__":
    sys.exit(main())
