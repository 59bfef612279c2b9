"""`tadpole serve`: the reward server's entry point, one function per concern.

- `settings`: the config from the flags, and the environment read once, here;
- `check_policy`: everything refused before a port is bound (token, bind policy, device and
  dtype, a missing model), each in one line;
- `start_metrics`, `start_http`: the Prometheus port and the HTTP endpoint;
- `wait_loaded`: the model loads in the background; Ctrl-C and SIGTERM end the wait;
- `shutdown`: every listener stops within one bound (grace + `STOP_BOUND_S`), exit status 0.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import threading
import time
from typing import Any

from tadpole.common.auth import TOKEN_ENV, validate_token
from tadpole.common.collector import freeze_startup_objects
from tadpole.common.grpc_server import (
    STOP_BOUND_S,
    allow_open_from_env,
    check_bind,
    exit_now,
    exit_watchdog,
    write_port_file,
)
from tadpole.common.serve_config import ServeConfig
from tadpole.common.signals import stop_on_signals, wait_stopped
from tadpole.config import parse

SHUTDOWN_GRACE_S = 2.0
"""`tadpole serve` lets in-flight calls finish this long after SIGTERM (then at most ~2 s more)."""

LOAD_PROGRESS_S = 15.0
"""Seconds between "still loading" lines while the scorers load (real models: minutes)."""

WATCHDOG_MARGIN_S = 0.4
"""The watchdog fires this long after the stop bound, if the process has not left by then."""


class Refused(Exception):
    """A start-up refusal: one line for stderr, and the exit status."""

    def __init__(self, line: str, code: int = 2):
        super().__init__(line)
        self.code = code


def say(line: str) -> None:
    print(f"tadpole serve: {line}", flush=True)


def settings(argv: list[str]) -> ServeConfig:
    """The config of the flags; $TADPOLE_TOKEN and $TADPOLE_ALLOW_NO_TOKEN read once, here."""
    config = parse(ServeConfig, argv, prog="tadpole serve")
    if config.token is None and os.environ.get(TOKEN_ENV):
        config = dataclasses.replace(config, token=os.environ[TOKEN_ENV])
    if allow_open_from_env():
        config = dataclasses.replace(config, insecure_no_token=True)
    return config


def check_policy(config: ServeConfig) -> None:
    """Refused (one line) for what must not start: a bad token, an open non-loopback address,
    a bad device or dtype, a model that is not there (before anything listens)."""
    from tadpole.server.models import ModelNotFoundError, check_device_dtype, resolve_model_dir

    try:
        if config.token is not None:
            validate_token(config.token)
        check_bind(config.host, config.token, config.insecure_no_token, "score")
        if "diffusion" in (config.scorer, config.video_scorer) or config.scorer == "clip":
            check_device_dtype(config.device, config.dtype)
        if config.scorer == "diffusion":
            resolve_model_dir(config.model, required=())
        if config.scorer == "clip":
            from tadpole.server.clip import resolve_clip_dir

            resolve_clip_dir(config.clip_model)
        if config.video_scorer == "diffusion":
            resolve_model_dir(config.video_model, required=())
    except (ValueError, ModelNotFoundError) as e:
        raise Refused(str(e)) from None


def start_metrics(config: ServeConfig, metrics: Any) -> Any:
    """The Prometheus port (--metrics-port), bound first: a taken port fails before loading."""
    if config.metrics_port is None:
        return None
    from tadpole.server.metrics import MetricsServer

    server = MetricsServer(
        metrics, config.host, config.metrics_port, tls_cert=config.tls_cert, tls_key=config.tls_key
    )
    try:
        server.start()
    except OSError as e:
        raise Refused(f"metrics port {config.metrics_port}: {e}") from None
    return server


def start_http(config: ServeConfig, server: Any, metrics: Any) -> Any:
    """The HTTP endpoint (--http-port) on the same scoring core, or None."""
    if config.http_port is None:
        return None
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
        port = http.start()
    except OSError as e:
        raise Refused(f"HTTP: {e}") from None
    say(f"HTTP on {http.scheme}://{config.host}:{port} (docs at /docs)")
    return http


def wait_loaded(server: Any, config: ServeConfig, stop: threading.Event) -> Any:
    """server.wait_ready(), saying every LOAD_PROGRESS_S which scorer is still loading;
    None if `stop` was set first (Ctrl-C or SIGTERM while loading)."""
    started = last = time.monotonic()
    while not stop.is_set():
        try:
            return server.wait_ready(0.2)
        except TimeoutError as e:
            if e is server.load_error:
                raise
        if time.monotonic() - last < LOAD_PROGRESS_S:
            continue
        last = time.monotonic()
        if server.core is None:
            model = {"diffusion": config.model, "clip": config.clip_model}.get(config.scorer)
            what = f"image scorer ({model or 'mock'})"
        else:
            video = config.video_model if config.video_scorer == "diffusion" else "mock"
            what = f"video scorer ({video})"
        say(f"still loading the {what}: {last - started:.0f} s")
    return None


def shutdown(server: Any, listeners: list[Any], grace: float = SHUTDOWN_GRACE_S) -> bool:
    """Stop gRPC and every other listener side by side, within grace + STOP_BOUND_S.

    True if all confirmed their stop in time; a watchdog ends the process with status 0
    shortly after the bound if something still holds it.
    """
    bound = grace + STOP_BOUND_S
    deadline = time.monotonic() + bound
    exit_watchdog(bound + WATCHDOG_MARGIN_S, "tadpole serve")
    stoppers = []
    for listener in listeners:  # HTTP (its own grace) and the metrics port, beside gRPC
        stopper = threading.Thread(target=_stop_listener, args=(listener, grace), daemon=True)
        stopper.start()
        stoppers.append(stopper)
    clean = server.stop(grace=grace)
    for stopper in stoppers:
        stopper.join(max(0.0, deadline - time.monotonic()))
        clean = clean and not stopper.is_alive()
    return clean


def _stop_listener(listener: Any, grace: float) -> None:
    from tadpole.server.metrics import MetricsServer

    if isinstance(listener, MetricsServer):
        listener.stop()
    else:  # HttpServer: in-flight requests get `grace`
        listener.stop(grace)


def _banner(config: ServeConfig, port: int, threads: tuple[int, int, str]) -> None:
    what = {"diffusion": config.model, "clip": config.clip_model}.get(config.scorer, config.scorer)
    say(f"listening on {config.host}:{port}; loading {config.scorer} scorer ({what})")
    where = {"cores": "all the cores this process may use", "OMP_NUM_THREADS": "OMP_NUM_THREADS"}
    intra, interop, threads_from = threads
    say(
        f"torch uses {intra} intra-op and {interop} inter-op thread(s) "
        f"({where.get(threads_from, threads_from)}; set OMP_NUM_THREADS to change)"
    )
    if config.token is not None or config.tls_cert is not None:
        tls = "TLS on" if config.tls_cert is not None else "no TLS"
        auth = "a bearer token" if config.token is not None else "no token"
        say(f"{tls}; scoring needs {auth} (health stays open)")


def _serving(config: ServeConfig, server: Any, core: Any) -> None:
    scorers = [core.scorer]  # every loaded model: image, then video
    if server.video_core is not None:
        scorers.append(server.video_core.scorer)
    for scorer in scorers:
        info = scorer.info
        model = "" if info.model == info.kind else f" {info.model}"
        invariant = getattr(scorer, "batch_invariant", None)  # diffusion scorers only
        mode = "" if invariant is None else f", batch-invariant {'on' if invariant else 'off'}"
        say(
            f"SERVING {info.kind} scorer{model} on {info.device} "
            f"({info.dtype}, {info.resolution}px, {info.prediction_type}{mode})"
        )
    say(f"max batch {config.max_batch}, max delay {config.max_delay_ms} ms")


def _metrics_line(config: ServeConfig, metrics_http: Any, http: Any) -> str:
    if metrics_http is not None:
        return f"at {metrics_http.url}"
    if http is not None:
        return f"at {http.scheme}://{config.host}:{http.port}/metrics"
    return "off (set --metrics-port, or --http-port for /metrics there)"


def main(argv: list[str] | None = None) -> int:
    """`tadpole serve`: check, listen, load, serve until Ctrl-C or SIGTERM, stop in bound."""
    from tadpole.common.threads import configure_torch
    from tadpole.server.metrics import Metrics
    from tadpole.server.models import ModelNotFoundError, offline
    from tadpole.server.service import RewardServer

    offline()
    listeners: list[Any] = []
    server = None
    try:
        try:  # before any model loads: torch's pools are sized once
            threads = configure_torch()
        except ValueError as e:
            raise Refused(str(e)) from None
        config = settings(sys.argv[1:] if argv is None else argv)
        check_policy(config)
        stop = threading.Event()  # Ctrl-C or SIGTERM, installed before anything loads
        stop_on_signals(stop)
        metrics = Metrics()  # always: gRPC (image and video) and HTTP record into one registry
        try:
            server = RewardServer(config, metrics=metrics)
        except ValueError as e:
            raise Refused(str(e)) from None
        listeners.append(start_metrics(config, metrics))
        http = start_http(config, server, metrics)  # before gRPC: /metrics is up by SERVING
        listeners.append(http)
        try:
            port = server.start()
        except OSError as e:
            raise Refused(str(e)) from None
        write_port_file(config.port_file, port)
        _banner(config, port, threads)
        say(f"Prometheus metrics {_metrics_line(config, listeners[0], http)}")
        try:
            core = wait_loaded(server, config, stop)
        except ModelNotFoundError as e:
            raise Refused(str(e)) from None
        except Exception as e:
            raise Refused(f"loading the scorer failed: {type(e).__name__}: {e}", 1) from None
        if core is not None:
            freeze_startup_objects()  # loaded: what exists now lives as long as the process
            _serving(config, server, core)
            wait_stopped(stop)
    except Refused as e:
        print(f"tadpole serve: {e}", file=sys.stderr, flush=True)
        for listener in listeners:
            if listener is not None:
                _stop_listener(listener, 0.0)
        if server is not None and server.port:
            server.stop(0)
        return e.code
    say("shutting down")
    clean = shutdown(server, [x for x in listeners if x is not None])
    if not clean:
        say("stopped (some calls were still open)")
    exit_now(0)
    return 0  # not reached
