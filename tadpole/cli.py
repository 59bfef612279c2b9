"""The `tadpole` command: one entry point with subcommands."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

from tadpole.config import ArgumentParser, add_arguments, from_args


def _serve(args: argparse.Namespace) -> int:
    import dataclasses
    import os

    from tadpole.common.auth import ALLOW_NO_TOKEN_ENV, TOKEN_ENV, validate_token
    from tadpole.server.models import ModelNotFoundError, offline
    from tadpole.server.service import RewardServer, ServeConfig

    offline()
    from tadpole.common.threads import configure_torch

    try:  # before any model loads: torch's pools are sized once
        intra, interop, threads_from = configure_torch()
    except ValueError as e:
        print(f"tadpole serve: {e}", file=sys.stderr)
        return 2
    config = from_args(ServeConfig, args)
    if config.token is None and os.environ.get(TOKEN_ENV):  # read once, here at the entry point
        config = dataclasses.replace(config, token=os.environ[TOKEN_ENV])
    from tadpole.server.metrics import Metrics, MetricsServer

    metrics = Metrics()  # always: gRPC (image and video) and HTTP record into one registry
    allow_open = config.insecure_no_token or os.environ.get(ALLOW_NO_TOKEN_ENV, "") == "1"
    if config.token is None and not is_loopback(config.host) and not allow_open:
        print(
            f"tadpole serve: refusing to listen on {config.host} without a token: anyone who "
            f"reaches the port could score. Set {TOKEN_ENV} (or --token), or opt out with "
            f"--insecure-no-token / {ALLOW_NO_TOKEN_ENV}=1",
            file=sys.stderr,
        )
        return 2
    try:
        if config.token is not None:
            validate_token(config.token)
        if "diffusion" in (config.scorer, config.video_scorer):  # before the port is bound
            from tadpole.server.models import check_device_dtype

            check_device_dtype(config.device, config.dtype)
        server = RewardServer(config, metrics=metrics)
    except ValueError as e:
        print(f"tadpole serve: {e}", file=sys.stderr)
        return 2
    metrics_http = None
    if config.metrics_port is not None:  # bound first: a taken port fails before any loading
        metrics_http = MetricsServer(
            metrics,
            config.host,
            config.metrics_port,
            tls_cert=config.tls_cert,
            tls_key=config.tls_key,
        )
        try:
            metrics_http.start()
        except OSError as e:
            print(f"tadpole serve: metrics port {config.metrics_port}: {e}", file=sys.stderr)
            return 2
    try:
        port = server.start()
    except OSError as e:
        print(f"tadpole serve: {e}", file=sys.stderr)
        if metrics_http is not None:
            metrics_http.stop()
        return 2
    what = config.model if config.scorer == "diffusion" else "mock"
    print(
        f"tadpole serve: listening on {config.host}:{port}; loading {config.scorer} "
        f"scorer ({what})",
        flush=True,
    )
    where = {"cores": "all the cores this process may use", "OMP_NUM_THREADS": "OMP_NUM_THREADS"}
    print(
        f"tadpole serve: torch uses {intra} intra-op and {interop} inter-op thread(s) "
        f"({where.get(threads_from, threads_from)}; set OMP_NUM_THREADS to change)",
        flush=True,
    )
    if config.token is not None or config.tls_cert is not None:
        tls = "TLS on" if config.tls_cert is not None else "no TLS"
        auth = "a bearer token" if config.token is not None else "no token"
        print(f"tadpole serve: {tls}; scoring needs {auth} (health stays open)", flush=True)
    http = None
    if config.http_port is not None:
        from tadpole.server.http import HttpServer, create_app

        http = HttpServer(
            create_app(lambda: server.core, metrics=metrics, token=config.token, config=config),
            config.host,
            config.http_port,
            tls_cert=config.tls_cert,
            tls_key=config.tls_key,
            header_timeout_s=config.http_header_timeout_s,
            body_timeout_s=config.http_body_timeout_s,
            max_connections=config.http_max_connections,
        )
        try:
            http_port = http.start()
        except OSError as e:
            print(f"tadpole serve: HTTP: {e}", file=sys.stderr)
            if metrics_http is not None:
                metrics_http.stop()
            server.stop(0)
            return 2
        print(
            f"tadpole serve: HTTP on {http.scheme}://{config.host}:{http_port} (docs at /docs)",
            flush=True,
        )
    if metrics_http is not None:
        where_metrics = f"at {metrics_http.url}"
    elif http is not None:
        where_metrics = f"at {http.scheme}://{config.host}:{http_port}/metrics"
    else:
        where_metrics = "off (set --metrics-port, or --http-port for /metrics there)"
    print(f"tadpole serve: Prometheus metrics {where_metrics}", flush=True)
    if config.port_file:  # written atomically: readers never see a partial file
        tmp = Path(f"{config.port_file}.tmp")
        tmp.write_text(f"{port}\n")
        tmp.replace(config.port_file)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        core = _wait_loaded(server, config)
    except Exception as e:
        if http is not None:
            http.stop()
        if metrics_http is not None:
            metrics_http.stop()
        server.stop(0)
        if isinstance(e, ModelNotFoundError):
            print(f"tadpole serve: {e}", file=sys.stderr)
            return 2
        print(f"tadpole serve: loading the scorer failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    scorers = [core.scorer]  # every loaded model: image, then video
    if server.video_core is not None:
        scorers.append(server.video_core.scorer)
    for scorer in scorers:
        info = scorer.info
        model = "" if info.model == info.kind else f" {info.model}"
        invariant = getattr(scorer, "batch_invariant", None)  # diffusion scorers only
        mode = "" if invariant is None else f", batch-invariant {'on' if invariant else 'off'}"
        print(
            f"tadpole serve: SERVING {info.kind} scorer{model} on {info.device} "
            f"({info.dtype}, {info.resolution}px, {info.prediction_type}{mode})",
            flush=True,
        )
    print(
        f"tadpole serve: max batch {config.max_batch}, max delay {config.max_delay_ms} ms",
        flush=True,
    )
    stop.wait()
    print("tadpole serve: shutting down", flush=True)
    grace = SHUTDOWN_GRACE_S
    _exit_watchdog(grace + 8.0)
    http_stopper = None
    if http is not None:  # both protocols drain side by side, within one grace period
        http_stopper = threading.Thread(target=http.stop, args=(grace,), daemon=True)
        http_stopper.start()
    clean = server.stop(grace=grace)
    if metrics_http is not None:
        metrics_http.stop()
    if http_stopper is not None:
        http_stopper.join(grace + 2.0)
        clean = clean and not http_stopper.is_alive()
    if not clean:
        # grpcio did not confirm its stop (it can hang after broken streams), or uvicorn did
        # not end; their threads would hold the interpreter's exit: leave now, in bound.
        print("tadpole serve: stopped (some calls were still open)", flush=True)
        sys.stderr.flush()
        os._exit(0)
    return 0


def _exit_watchdog(seconds: float) -> None:
    """End the process `seconds` from now whatever still runs (grpcio's stop, a handler
    thread or an object's finaliser can hang the interpreter's exit): first os._exit(0) from
    a daemon thread, and SIGALRM's default action (terminate) as the last resort."""
    import os

    def leave() -> None:
        os.write(2, b"tadpole serve: shutdown did not finish in time; exiting\n")
        os._exit(0)

    timer = threading.Timer(seconds, leave)
    timer.daemon = True
    timer.start()
    signal.signal(signal.SIGALRM, signal.SIG_DFL)
    signal.alarm(int(seconds) + 5)


SHUTDOWN_GRACE_S = 2.0
"""`tadpole serve` lets in-flight calls finish this long after SIGTERM (then at most ~2 s more)."""


def is_loopback(host: str) -> bool:
    """Whether `host` names this machine's loopback only (0.0.0.0 and :: do not)."""
    import ipaddress

    if host.strip("[]").lower() in ("localhost", "localhost."):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:  # a host name other than localhost: it may resolve anywhere
        return False


class _BadImage(ValueError):
    """An image file that is missing or not an image (one line, no traceback)."""


LOAD_PROGRESS_S = 15.0
"""Seconds between "still loading" lines while the scorers load (real models: minutes)."""


def _wait_loaded(server, config):
    """server.wait_ready(), saying every LOAD_PROGRESS_S which scorer is still loading."""
    import time

    started = time.monotonic()
    while True:
        try:
            return server.wait_ready(LOAD_PROGRESS_S)
        except TimeoutError as e:
            if e is server.load_error:
                raise
        if server.core is None:
            what = f"image scorer ({config.model if config.scorer == 'diffusion' else 'mock'})"
        else:
            video = config.video_model if config.video_scorer == "diffusion" else "mock"
            what = f"video scorer ({video})"
        print(
            f"tadpole serve: still loading the {what}: {time.monotonic() - started:.0f} s",
            flush=True,
        )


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
        import os

        import grpc

        from tadpole.client import RewardClient
        from tadpole.common.auth import TOKEN_ENV

        token = args.token if args.token is not None else os.environ.get(TOKEN_ENV) or None
        try:
            client = RewardClient(
                args.server, timeout_s=args.timeout, token=token, tls=args.tls_ca or False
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
        try:
            jobs = [
                ScoreJob(
                    im[None],
                    args.prompt,
                    np.array([s], np.uint64),
                    noise_samples=max(1, args.noise_samples),
                    variant=args.variant or "paper",
                    negative_prompt=args.negative_prompt,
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
    "run": (
        "tadpole.job.run",
        "tadpole.job.plan:build_parser",
        "run it all locally: reward server(s), learner and actors",
    ),
    "actor": (
        "tadpole.actor.process",
        "tadpole.actor.process:build_parser",
        "step environments, score their frames, ship episodes",
    ),
    "learn": (
        "tadpole.learner.process",
        "tadpole.learner.config:build_parser",
        "the TD-MPC learner serving LearnerService",
    ),
    "train-toy-model": (
        "tadpole.toy.train",
        "tadpole.toy.config:build_train_parser",
        "train the toy cartpole text-to-image model",
    ),
    "eval-reward": (
        "tadpole.toy.evaluate",
        "tadpole.toy.config:build_eval_parser",
        "semantic report of a reward model on held-out frames",
    ),
}
"""Subcommands whose module parses its own flags: (module with `main(argv)`, its light parser
`module:function` that imports no torch, diffusers, MuJoCo or gymnasium, summary)."""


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
    from tadpole.common.serve_config import ServeConfig

    parser = ArgumentParser(
        prog="tadpole",
        description="TADPoLe: dense RL rewards from frozen text-to-image and text-to-video "
        "diffusion models.",
    )
    parser.add_argument("--log-level", default="WARNING", help="Python logging level")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("serve", help="run the gRPC reward server", description=ServeConfig.__doc__)
    add_arguments(p, ServeConfig)
    p.set_defaults(fn=_serve)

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
        help="reward variant (default: the server's; in-process: paper)",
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

        module_name, parser_at, _ = DELEGATED[argv[at]]
        rest = argv[at + 1 :]
        parser_module, _, parser_fn = parser_at.partition(":")
        # --help and bad flags are answered here, before the heavy module is imported
        # (each module reads its own environment, e.g. $TADPOLE_TOKEN, at its entry point)
        getattr(importlib.import_module(parser_module), parser_fn)().parse_args(rest)
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as e:
            return _missing_extra(argv[at], e)
        return int(module.main(rest) or 0)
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
