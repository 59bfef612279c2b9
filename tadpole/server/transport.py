"""The gRPC server's transport guards: safe parsing, bounded details, admission.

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
- `Admission` counts scoring calls and the request bytes they hold, so that overload is
  refused at once (RESOURCE_EXHAUSTED) instead of waiting in a queue, and a reserve of worker
  threads always stays free for health checks and GetInfo.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from typing import Any

import grpc

MAX_DETAIL_CHARS = 300
"""Longest status detail sent (the HTTP endpoint cuts its `detail` at the same length)."""


def one_line(text: object, limit: int = MAX_DETAIL_CHARS) -> str:
    """`text` on one line, cut to `limit` characters (ending in "...")."""
    s = " ".join(str(text).split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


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
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, unparseable_reason(message))
        yield message


class SafeParseInterceptor(grpc.ServerInterceptor):
    """Safe deserializers and bounded details on every method (see the module docstring).

    `sentinel_streams` names the stream methods ("/pkg.Service/Method") whose servicer
    handles `is_unparseable` messages itself; other streams are aborted at a bad message.
    """

    def __init__(self, sentinel_streams: frozenset[str] = frozenset()):
        self._sentinel_streams = sentinel_streams

    def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], grpc.RpcMethodHandler | None],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler | None:
        handler = continuation(handler_call_details)
        if handler is None:
            return None
        method: str = handler_call_details.method
        passes_sentinel = method in self._sentinel_streams
        deserializer = handler.request_deserializer
        changes: dict[str, Any] = {}
        if deserializer is not None:
            changes["request_deserializer"] = safe_deserializer(deserializer)
        if handler.request_streaming:
            kind = "stream_stream" if handler.response_streaming else "stream_unary"
            behaviour = getattr(handler, kind)

            def streamed(requests: Iterator, context: grpc.ServicerContext) -> Any:
                bounded = BoundedContext(context)
                if not passes_sentinel:
                    requests = _checked_stream(requests, bounded)
                return behaviour(requests, bounded)

            changes[kind] = streamed
        else:
            kind = "unary_stream" if handler.response_streaming else "unary_unary"
            behaviour = getattr(handler, kind)

            def unary(request: Any, context: grpc.ServicerContext) -> Any:
                if is_unparseable(request):
                    context.abort(grpc.StatusCode.INVALID_ARGUMENT, unparseable_reason(request))
                return behaviour(request, BoundedContext(context))

            changes[kind] = unary
        return handler._replace(**changes)  # type: ignore[attr-defined]


class Admission:
    """Scoring calls and request bytes in flight, each bounded; refusals are immediate.

    `calls` bounds the gRPC calls that hold a worker thread for scoring (Score, ScoreClip and
    video streams), so that the server's remaining threads stay free for health and GetInfo.
    `max_bytes` bounds the request bytes held by scoring on every protocol.
    """

    def __init__(self, max_calls: int, max_bytes: int):
        if max_calls < 1 or max_bytes < 1:
            raise ValueError("max_calls and max_bytes must be >= 1")
        self.max_calls = max_calls
        self.max_bytes = max_bytes
        self.calls = 0
        self.bytes = 0
        self.refused_calls = 0
        self.refused_bytes = 0
        self._lock = threading.Lock()

    def try_call(self) -> str | None:
        """Take a call slot: None if taken, else the one-line reason for refusing."""
        with self._lock:
            if self.calls >= self.max_calls:
                self.refused_calls += 1
                return f"{self.calls} scoring calls are in progress; the limit is {self.max_calls}"
            self.calls += 1
            return None

    def end_call(self) -> None:
        with self._lock:
            self.calls -= 1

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
