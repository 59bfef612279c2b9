"""Shared-token auth and TLS for the reward server's two protocols and the learner.

One optional token guards scoring on both protocols: gRPC clients send it as
`authorization: Bearer <token>` metadata, HTTP clients as the `Authorization: Bearer <token>`
header. A missing or wrong token gets UNAUTHENTICATED (gRPC) or 401 with
`WWW-Authenticate: Bearer` (HTTP), with a one-line reason. Tokens are compared in constant
time, as SHA-256 digests, so neither their content nor their length leaks through timing.

What stays open, and why: the health checks (`grpc.health.v1`, `GET /healthz`) for
orchestrators and load balancers, which carry no token; gRPC server reflection and the OpenAPI
pages (`/docs`, `/openapi.json`), which describe the API but serve no data; and Prometheus
`GET /metrics`, so a scraper needs no secret. Metrics reveal request counts, latencies and
queue depth, never frames, prompts or rewards; put the HTTP port behind a proxy if even that
must stay private.

A token on a plaintext connection can be read by anyone on the path: use it with TLS
(`--tls-cert/--tls-key`) beyond loopback or a private network.
"""

import hashlib
import hmac
from collections.abc import Awaitable, Callable, Collection
from pathlib import Path
from typing import Annotated, Any

import grpc

from tadpole.common.status import Unauthenticated, abort

TOKEN_ENV = "TADPOLE_TOKEN"
"""The environment variable that `tadpole serve`, `learn` and `score` read a token from."""

ALLOW_NO_TOKEN_ENV = "TADPOLE_ALLOW_NO_TOKEN"
"""Set to 1 to let `tadpole serve` or `learn` listen beyond loopback without a token (read once,
at the entry point; `tadpole.common.grpc_server.check_bind` is the policy)."""

AUTH_KEY = "authorization"
"""The gRPC metadata key (lower-case, as gRPC delivers it) and HTTP header of the token."""

MISSING = "missing token: send 'authorization: Bearer <token>'"
MALFORMED = "the authorization value must be 'Bearer <token>'"
WRONG = "invalid token"


def validate_token(token: str) -> str:
    """`token` if it can travel as gRPC metadata and an HTTP header; ValueError saying why not."""
    if not token:
        raise ValueError("the token is empty")
    if not token.isascii() or not token.isprintable() or any(c.isspace() for c in token):
        raise ValueError("the token must be printable ASCII without spaces")
    return token


def token_matches(expected: str, presented: str) -> bool:
    """Constant-time comparison (digests first, so the length does not leak either)."""
    return hmac.compare_digest(
        hashlib.sha256(expected.encode()).digest(), hashlib.sha256(presented.encode()).digest()
    )


def bearer_reason(expected: str, value: str | None) -> str | None:
    """None if the authorization `value` carries `expected`, else the one-line reason."""
    if value is None or not value.strip():
        return MISSING
    scheme, _, presented = value.strip().partition(" ")
    if scheme.lower() != "bearer" or not presented.strip():
        return MALFORMED
    return None if token_matches(expected, presented.strip()) else WRONG


# --- gRPC ----------------------------------------------------------------------------------


class TokenInterceptor(grpc.ServerInterceptor):
    """Refuses calls to `services` without the token, with UNAUTHENTICATED and a reason.

    Other services (health, reflection) pass untouched. A refused call's request bytes are
    never parsed. `on_reject(method)` is told of each refusal (for metrics).
    """

    def __init__(
        self,
        token: str,
        services: Collection[str],
        *,
        on_reject: Callable[[str], None] | None = None,
    ):
        self._token = validate_token(token)
        self._services = frozenset(services)
        self._on_reject = on_reject

    def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], grpc.RpcMethodHandler | None],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler | None:
        method: str = handler_call_details.method  # "/package.Service/Method"
        handler = continuation(handler_call_details)
        if handler is None or method.split("/")[1] not in self._services:
            return handler
        values = [v for k, v in handler_call_details.invocation_metadata or () if k == AUTH_KEY]
        reason = (
            MALFORMED if len(values) > 1 else bearer_reason(self._token, next(iter(values), None))
        )
        if reason is None:
            return handler
        if self._on_reject is not None:
            self._on_reject(method)
        return _refusal(handler, reason)


def _refusal(handler: grpc.RpcMethodHandler, reason: str) -> grpc.RpcMethodHandler:
    """A handler of `handler`'s kind that aborts with UNAUTHENTICATED (no deserialiser)."""

    def refuse(request: Any, context: grpc.ServicerContext) -> Any:
        abort(context, Unauthenticated(reason))

    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(refuse)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(refuse)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(refuse)
    return grpc.unary_unary_rpc_method_handler(refuse)


# --- TLS -----------------------------------------------------------------------------------


def read_tls_files(cert: str | None, key: str | None) -> tuple[bytes, bytes] | None:
    """The PEM (certificate chain, private key), None when TLS is off; ValueError saying why."""
    if cert is None and key is None:
        return None
    if cert is None or key is None:
        raise ValueError("TLS needs both --tls-cert and --tls-key")
    pems = []
    for what, path, marker in (("certificate", cert, b"CERTIFICATE"), ("key", key, b"KEY")):
        try:
            pem = Path(path).read_bytes()
        except OSError as e:
            raise ValueError(f"cannot read the TLS {what} file {path}: {e.strerror or e}") from None
        if b"-----BEGIN" not in pem or marker not in pem:
            raise ValueError(f"the TLS {what} file {path} is not PEM")
        pems.append(pem)
    return pems[0], pems[1]


def server_credentials(cert: str | None, key: str | None) -> grpc.ServerCredentials | None:
    """gRPC server credentials from PEM files, None when TLS is off."""
    pems = read_tls_files(cert, key)
    if pems is None:
        return None
    chain, private_key = pems
    return grpc.ssl_server_credentials([(private_key, chain)])


# --- HTTP ----------------------------------------------------------------------------------


def http_token_guard(
    token: str, *, on_reject: Callable[[str], None] | None = None
) -> Callable[..., Awaitable[None]]:
    """A FastAPI dependency: 401 + `WWW-Authenticate: Bearer` unless the request has `token`.

    It runs before the route reads the body, so a refused request's body is never read.
    `on_reject(path)` is told of each refusal (for metrics). The OpenAPI page shows the
    bearer scheme on the routes that use it.
    """
    from fastapi import HTTPException, Request, Security
    from fastapi.security import HTTPBearer

    expected = validate_token(token)
    scheme = HTTPBearer(auto_error=False, description="The server's shared token")

    async def require_token(request: Request, _: Annotated[Any, Security(scheme)]) -> None:
        reason = bearer_reason(expected, request.headers.get(AUTH_KEY))
        if reason is None:
            return
        if on_reject is not None:
            on_reject(request.url.path)
        challenge = "Bearer" if reason == MISSING else 'Bearer error="invalid_token"'
        raise HTTPException(401, reason, headers={"WWW-Authenticate": challenge})

    return require_token
