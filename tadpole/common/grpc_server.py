"""The one gRPC server builder: the reward, video and learner services are all built here.

`GrpcServer` gives every service the project starts the same
- interceptors: safe parsing of every request and bounded details
  (`tadpole.common.transport`), the token check on the guarded services
  (`tadpole.common.auth`), and every refusal reported to one `on_refused(method, code)` hook
  (the reward server counts them in its metrics);
- admission: every call takes a slot in one of three pools, each bounded apart, so that no
  kind of call can shut out another. `work`: the services' own calls (Score, ScoreClip and
  video streams; Act and PutEpisode). `quick`: health Check and the `quick_methods` (GetInfo).
  `watch`: health Watch and reflection streams, which need no token and stay open as long as
  a client likes. A call past its pool's bound is refused at once with RESOURCE_EXHAUSTED;
  the worker threads are the pools' sum, so a call never waits in a queue;
- bind policy (`check_bind`): no address beyond loopback without a token, unless told;
- shutdown bound: `stop` returns within grace + `STOP_BOUND_S` whatever the clients do, and
  `exit_watchdog` ends a process that still has not left by its deadline with os._exit, from
  a thread (never a signal that a supervisor would read as a crash).
"""

from __future__ import annotations

import ipaddress
import logging
import os
import socket
import threading
import time
from collections.abc import Callable, Collection, Iterator
from concurrent import futures
from dataclasses import dataclass
from typing import Any, Literal

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from tadpole.common.auth import ALLOW_NO_TOKEN_ENV, TOKEN_ENV, TokenInterceptor, server_credentials
from tadpole.common.status import Overloaded, abort
from tadpole.common.transport import (
    HandlerInterceptor,
    SafeParseInterceptor,
    Slots,
    handler_kind,
)

log = logging.getLogger("tadpole.grpc")

Pool = Literal["work", "quick", "watch"]

HEALTH_SERVICE = health.SERVICE_NAME
REFLECTION_SERVICES = frozenset(
    {"grpc.reflection.v1alpha.ServerReflection", "grpc.reflection.v1.ServerReflection"}
)
WATCH_STREAMS = 16
"""Health Watch and reflection streams open at once, per server (a load balancer needs one)."""
REFUSAL_THREADS = 8
"""Worker threads beyond the pools, so that refusing a call past its pool never waits."""
STOP_BOUND_S = 1.5
"""How long `stop` waits past its grace period for grpcio to confirm."""


def pool_of(method: str, quick_methods: Collection[str] = ()) -> Pool:
    """The pool a method ("/package.Service/Method") takes its slot in."""
    service = method.lstrip("/").partition("/")[0]
    if service in REFLECTION_SERVICES or method == f"/{HEALTH_SERVICE}/Watch":
        return "watch"
    if service == HEALTH_SERVICE or method in quick_methods:
        return "quick"
    return "work"


# --- bind policy -----------------------------------------------------------------------------


def is_loopback(host: str) -> bool:
    """Whether `host` names this machine's loopback only (0.0.0.0 and :: do not)."""
    name = host.strip("[]").lower()
    if name in ("localhost", "localhost."):
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:  # a host name other than localhost: it may resolve anywhere
        return False


def allow_open_from_env() -> bool:
    """Whether TADPOLE_ALLOW_NO_TOKEN=1 (read once, at a process's entry point)."""
    return os.environ.get(ALLOW_NO_TOKEN_ENV, "") == "1"


def check_bind(host: str, token: str | None, allow_open: bool, what: str = "call it") -> None:
    """ValueError (one line) for listening beyond loopback without a token, unless allowed."""
    if token is None and not allow_open and not is_loopback(host):
        raise ValueError(
            f"refusing to listen on {host} without a token: anyone who reaches the port could "
            f"{what}. Set {TOKEN_ENV} (or --token), or opt out with --insecure-no-token / "
            f"{ALLOW_NO_TOKEN_ENV}=1"
        )


def can_bind(host: str, port: int) -> bool:
    """Whether (host, port) can be bound now, as gRPC binds it (SO_REUSEADDR, TCP)."""
    try:
        infos = socket.getaddrinfo(host.strip("[]") or None, port, type=socket.SOCK_STREAM)
    except OSError:
        return False
    for family, kind, proto, _, sockaddr in infos:
        with socket.socket(family, kind, proto) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                probe.bind(sockaddr)
            except OSError:
                return False
    return True


# --- admission -------------------------------------------------------------------------------


class PoolInterceptor(HandlerInterceptor):
    """Every call holds a slot of its pool while it runs; past the bound: RESOURCE_EXHAUSTED."""

    def __init__(
        self,
        slots: dict[Pool, Slots],
        quick_methods: Collection[str] = (),
        on_refused: Callable[[str, str], None] | None = None,
    ):
        self._slots = slots
        self._quick = frozenset(quick_methods)
        self._on_refused = on_refused

    def _take(self, slots: Slots, method: str, context: grpc.ServicerContext) -> None:
        refused = slots.try_take()
        if refused is not None:
            if self._on_refused is not None:
                self._on_refused(method, "RESOURCE_EXHAUSTED")
            abort(context, Overloaded(refused))

    def wrap(self, handler: grpc.RpcMethodHandler, method: str) -> grpc.RpcMethodHandler:
        slots = self._slots[pool_of(method, self._quick)]
        kind = handler_kind(handler)
        behaviour = getattr(handler, kind)
        take = self._take

        if handler.response_streaming:

            def held(request: Any, context: grpc.ServicerContext) -> Iterator:
                take(slots, method, context)
                try:
                    yield from behaviour(request, context)
                finally:
                    slots.release()
        else:

            def held(request: Any, context: grpc.ServicerContext) -> Any:  # type: ignore[misc]
                take(slots, method, context)
                try:
                    return behaviour(request, context)
                finally:
                    slots.release()

        return handler._replace(**{kind: held})  # type: ignore[attr-defined]


@dataclass(frozen=True)
class Pools:
    """The bounds of a server's three pools (module docstring)."""

    work: int
    quick: int
    watch: int = WATCH_STREAMS

    @property
    def threads(self) -> int:
        """Worker threads: every pool full at once, and room to refuse more."""
        return self.work + self.quick + self.watch + REFUSAL_THREADS


# --- the server ------------------------------------------------------------------------------


class GrpcServer:
    """A grpc.server with the project's interceptors, pools, health, bind policy and stop bound.

    `guarded` names the services that need `token` (health and reflection stay open);
    `sentinel_streams` the stream methods whose servicer handles unparseable messages itself.
    Add servicers to `.grpc`, set health with `set_health`, then `start()`.
    """

    def __init__(
        self,
        *,
        host: str,
        port: int,
        guarded: Collection[str],
        work: Slots,
        quick: int,
        watch: int = WATCH_STREAMS,
        token: str | None = None,
        allow_open: bool = False,
        tls_cert: str | None = None,
        tls_key: str | None = None,
        max_message_bytes: int = 64 * 2**20,
        quick_methods: Collection[str] = (),
        sentinel_streams: Collection[str] = (),
        on_refused: Callable[[str, str], None] | None = None,
        thread_prefix: str = "tadpole-rpc",
    ):
        check_bind(host, token, allow_open)
        self.host, self.requested_port = host, port
        self.guarded = tuple(guarded)
        self.pools = Pools(work=work.limit, quick=quick, watch=watch)
        self.slots: dict[Pool, Slots] = {
            "work": work,
            "quick": Slots("health checks and info calls", quick),
            "watch": Slots("health-watch and reflection streams", watch),
        }
        self._credentials = server_credentials(tls_cert, tls_key)
        interceptors: list[grpc.ServerInterceptor] = [
            SafeParseInterceptor(frozenset(sentinel_streams))
        ]
        if token is not None:
            on_reject = None if on_refused is None else (lambda m: on_refused(m, "UNAUTHENTICATED"))
            interceptors.append(TokenInterceptor(token, self.guarded, on_reject=on_reject))
        interceptors.append(PoolInterceptor(self.slots, quick_methods, on_refused))
        threads = self.pools.threads
        self._executor = futures.ThreadPoolExecutor(threads, thread_name_prefix=thread_prefix)
        self.grpc = grpc.server(
            self._executor,
            options=[
                ("grpc.max_receive_message_length", max_message_bytes),
                ("grpc.max_send_message_length", max_message_bytes),
                ("grpc.so_reuseport", 0),
            ],
            interceptors=interceptors,
            # a backstop only: the pools refuse first, so no call waits for a thread
            maximum_concurrent_rpcs=threads,
        )
        self.health = health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.grpc)
        self.port = 0

    def enable_reflection(self) -> None:
        """Server reflection for the guarded services and health (optional: the server extra)."""
        try:
            from grpc_reflection.v1alpha import reflection
        except ImportError:
            return
        names = (*self.guarded, HEALTH_SERVICE, reflection.SERVICE_NAME)
        reflection.enable_server_reflection(names, self.grpc)

    def set_health(self, serving: bool, services: Collection[str] | None = None) -> None:
        """SERVING or NOT_SERVING for "" and `services` (default: every guarded service)."""
        status = (
            health_pb2.HealthCheckResponse.SERVING
            if serving
            else health_pb2.HealthCheckResponse.NOT_SERVING
        )
        for name in ("", *(self.guarded if services is None else services)):
            self.health.set(name, status)

    def start(self) -> int:
        """Listen; OSError (one line, naming the port) if the address cannot be bound."""
        address = f"{self.host}:{self.requested_port}"
        in_use = OSError(
            f"cannot listen on {address}: port {self.requested_port} is in use or the "
            "address is not this machine's"
        )
        if self.requested_port and not can_bind(self.host, self.requested_port):
            raise in_use  # checked here first, so grpc's core logs no error lines of its own
        try:
            if self._credentials is None:
                self.port = self.grpc.add_insecure_port(address)
            else:
                self.port = self.grpc.add_secure_port(address, self._credentials)
        except RuntimeError:  # grpcio: "Failed to bind to address ..."
            self.port = 0
        if self.port == 0:
            raise in_use
        self.grpc.start()
        return self.port

    def stop(
        self,
        grace: float | None = 1.0,
        *,
        bound_s: float = STOP_BOUND_S,
        then: Callable[[], None] | None = None,
        after_grace: Callable[[], None] | None = None,
    ) -> bool:
        """NOT_SERVING, let calls finish within `grace`, then cancel them; bounded.

        `then` runs right after the stop began (e.g. ending open streams); `after_grace`
        once the grace ran out with calls still open (e.g. failing the work their handlers
        wait on, so that their threads return). Returns within grace + bound_s whatever
        clients do: True if grpcio confirmed the stop, False if not (grpcio's stop can hang
        after some broken streams; a process that gets False should leave with os._exit).
        """
        grace = grace or 0.0
        self.health.enter_graceful_shutdown()
        stopped = self.grpc.stop(grace)
        if then is not None:
            then()
        clean = stopped.wait(grace)
        if not clean and after_grace is not None:
            after_grace()
        clean = clean or stopped.wait(bound_s)
        if not clean:
            log.warning("the gRPC server did not confirm its stop within %.1f s", bound_s)
        self._executor.shutdown(wait=False, cancel_futures=True)
        return clean


def exit_watchdog(seconds: float, what: str, code: int = 0) -> threading.Thread:
    """End the process `seconds` from now with `code`, whatever still runs (grpcio's stop, a
    handler thread or a finaliser can hang the interpreter's exit). A daemon thread calls
    os._exit; no signal is used, so the exit status is `code`, never a crash."""

    def leave() -> None:
        time.sleep(max(0.0, seconds))
        os.write(2, f"{what}: shutdown did not finish in time; exiting\n".encode())
        os._exit(code)

    thread = threading.Thread(target=leave, name="tadpole-exit-watchdog", daemon=True)
    thread.start()
    return thread


def exit_now(code: int) -> None:
    """Flush and leave with `code` at once, after an orderly stop: the interpreter's own exit
    can wait on handler threads grpcio or uvicorn still hold, or spend seconds tearing down
    torch and large buffers (the learner: 15 s under load), past the bound."""
    import sys

    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def write_port_file(path: str | None, port: int) -> None:
    """The bound port for whoever started the process (the job, a test), written atomically:
    a reader never sees a partial file. Written once the server listens, before anything
    says so on stdout, so a reader that waits for that line finds the file."""
    if not path:
        return
    from pathlib import Path

    tmp = Path(f"{path}.tmp")
    tmp.write_text(f"{port}\n")
    tmp.replace(path)
