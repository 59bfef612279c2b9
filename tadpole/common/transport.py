"""The gRPC servers' transport guards: safe parsing, bounded details, admission slots.

Every server gets these through the one builder, `tadpole.common.grpc_server`.

- `SafeParseInterceptor` wraps every method's request deserializer so that bytes that do not
  parse become `UNPARSEABLE` instead of an exception inside grpcio. grpcio answers such a
  message with INTERNAL and a logged traceback, and leaks about 19 KB each time (a known
  grpcio problem); with the wrapper the call is answered INVALID_ARGUMENT in one line and
  nothing leaks. Unary calls are refused before the servicer runs; a stream hands the servicer
  the sentinel (`is_unparseable`) where the bad message was, or, for services that do not look
  for it (health, reflection), aborts the stream there.
- The same interceptor hands every servicer a context whose `abort` and `set_details` cut the
  details to one line of at most `MAX_DETAIL_CHARS` (HTTP cuts at the same length), so an echo
  of client input can never push the trailers past gRPC's metadata limit.
- `Slots` bounds the calls of one kind in flight; a call past the bound is refused at once
  (RESOURCE_EXHAUSTED) instead of waiting in a queue. `Admission` is the work slots of a
  server together with the request bytes its scoring holds on every protocol.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from typing import Any

import grpc

from tadpole.common.status import MAX_DETAIL_CHARS, InvalidRequest, abort, one_line

__all__ = ["MAX_DETAIL_CHARS", "Admission", "SafeParseInterceptor", "Slots", "one_line"]


class _Unparseable:
    """The request bytes did not parse as the method's message type."""

    __slots__ = ("reason",)

    def __init__(self, reason: str):
        self.reason = reason

    def __repr__(self) -> str:
        return f"<unparseable request: {self.reason}>"


def is_unparseable(message: object) -> bool:
    """Whether a request (or stream message) is the sentinel of bytes that did not parse."""
    return isinstance(message, _Unparseable)


def unparseable_reason(message: object) -> str:
    """The one-line refusal for an unparseable message."""
    reason = message.reason if isinstance(message, _Unparseable) else "unknown"
    return one_line(f"the request is not a valid protobuf message ({reason})")


def safe_deserializer(deserialize: Callable[[bytes], Any]) -> Callable[[bytes], Any]:
    """`deserialize`, answering the `UNPARSEABLE` sentinel instead of raising."""

    def parse(data: bytes) -> Any:
        try:
            return deserialize(data)
        except Exception as e:  # protobuf's DecodeError, and anything else a parser raises
            return _Unparseable(type(e).__name__)

    return parse


class BoundedContext:
    """A servicer context whose details are cut to one line (everything else delegated)."""

    def __init__(self, context: grpc.ServicerContext):
        self._context = context

    def abort(self, code: grpc.StatusCode, details: str) -> None:
        self._context.abort(code, one_line(details))

    def set_details(self, details: str) -> None:
        self._context.set_details(one_line(details))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._context, name)


def _checked_stream(requests: Iterator, context: grpc.ServicerContext) -> Iterator:
    """Abort the call at the first unparseable message (for services that do not expect it)."""
    for message in requests:
        if is_unparseable(message):
            abort(context, InvalidRequest(unparseable_reason(message)))
        yield message


class HandlerInterceptor(grpc.ServerInterceptor):
    """A server interceptor that rewrites each method's handler: subclasses give `wrap`."""

    def wrap(self, handler: grpc.RpcMethodHandler, method: str) -> grpc.RpcMethodHandler:
        raise NotImplementedError

    def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], grpc.RpcMethodHandler | None],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler | None:
        handler = continuation(handler_call_details)
        return None if handler is None else self.wrap(handler, handler_call_details.method)


def handler_kind(handler: grpc.RpcMethodHandler) -> str:
    """The handler's behaviour attribute: "unary_unary", "unary_stream", ..."""
    streaming_in = "stream" if handler.request_streaming else "unary"
    return f"{streaming_in}_{'stream' if handler.response_streaming else 'unary'}"


class SafeParseInterceptor(HandlerInterceptor):
    """Safe deserializers and bounded details on every method (see the module docstring).

    `sentinel_streams` names the stream methods ("/pkg.Service/Method") whose servicer
    handles `is_unparseable` messages itself; other streams are aborted at a bad message.
    """

    def __init__(self, sentinel_streams: frozenset[str] = frozenset()):
        self._sentinel_streams = sentinel_streams

    def wrap(self, handler: grpc.RpcMethodHandler, method: str) -> grpc.RpcMethodHandler:
        passes_sentinel = method in self._sentinel_streams
        deserializer = handler.request_deserializer
        changes: dict[str, Any] = {}
        if deserializer is not None:
            changes["request_deserializer"] = safe_deserializer(deserializer)
        kind = handler_kind(handler)
        behaviour = getattr(handler, kind)
        if handler.request_streaming:

            def streamed(requests: Iterator, context: grpc.ServicerContext) -> Any:
                bounded = BoundedContext(context)
                if not passes_sentinel:
                    requests = _checked_stream(requests, bounded)
                return behaviour(requests, bounded)

            changes[kind] = streamed
        else:

            def unary(request: Any, context: grpc.ServicerContext) -> Any:
                if is_unparseable(request):
                    abort(context, InvalidRequest(unparseable_reason(request)))
                return behaviour(request, BoundedContext(context))

            changes[kind] = unary
        return handler._replace(**changes)  # type: ignore[attr-defined]


class Slots:
    """At most `limit` calls of one kind in flight; `try_take` refuses at once past it."""

    def __init__(self, what: str, limit: int):
        if limit < 1:
            raise ValueError(f"the limit of {what} must be >= 1, got {limit}")
        self.what = what
        self.limit = limit
        self.in_use = 0
        self.refused = 0
        self._lock = threading.Lock()

    def try_take(self) -> str | None:
        """Take a slot: None if taken, else the one-line reason for refusing."""
        with self._lock:
            if self.in_use >= self.limit:
                self.refused += 1
                return f"{self.in_use} {self.what} are in progress; the limit is {self.limit}"
            self.in_use += 1
            return None

    def release(self) -> None:
        with self._lock:
            self.in_use -= 1


class Admission:
    """Work calls and request bytes in flight, each bounded; refusals are immediate.

    `work` bounds the gRPC calls that hold a worker thread for the service's work (Score,
    ScoreClip and video streams; the builder takes and releases its slots around every such
    call), so that the server's other pools stay free for health and GetInfo. `max_bytes`
    bounds the request bytes held by scoring on every protocol.
    """

    def __init__(self, max_calls: int, max_bytes: int):
        if max_calls < 1 or max_bytes < 1:
            raise ValueError("max_calls and max_bytes must be >= 1")
        self.work = Slots("scoring calls", max_calls)
        self.max_bytes = max_bytes
        self.bytes = 0
        self.refused_bytes = 0
        self._lock = threading.Lock()

    @property
    def calls(self) -> int:
        """Work calls in flight."""
        return self.work.in_use

    @property
    def max_calls(self) -> int:
        return self.work.limit

    def try_bytes(self, n: int) -> str | None:
        """Reserve `n` request bytes: None if reserved, else the one-line reason for refusing."""
        with self._lock:
            if self.bytes + n > self.max_bytes and self.bytes > 0:
                self.refused_bytes += 1
                return (
                    f"{self.bytes} request bytes are in flight; {n} more would pass the "
                    f"{self.max_bytes}-byte limit"
                )
            self.bytes += n
            return None

    def release_bytes(self, n: int) -> None:
        with self._lock:
            self.bytes -= n
