"""gRPC channel settings every client of the reward service shares: targets, options, TLS,
the bearer token, and the ONE retry policy.

Retries live in one layer. A client made with `retry=True` (the default, for scripts and the
Gymnasium wrappers) lets gRPC retry transient failures (`RETRYABLE`) a few times with capped
exponential backoff, and waits for a connection. A caller with its own, longer-lived retry
loop (the actor, which must ride out a restart that takes minutes) makes its client with
`retry=False`: each call fails at once and the caller's loop alone decides when to try again.
INTERNAL and UNKNOWN are never retried: a deterministic server failure must surface, not
repeat forever with the same seeds.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import grpc

SERVICE = "tadpole.v1.RewardService"
VIDEO_SERVICE = "tadpole.v1.VideoRewardService"

Tls = bool | str | os.PathLike[str]
"""False: plaintext; True: TLS against the system roots; a path: TLS against that CA file."""

RETRYABLE = frozenset(
    {
        grpc.StatusCode.UNAVAILABLE,
        grpc.StatusCode.DEADLINE_EXCEEDED,
        grpc.StatusCode.RESOURCE_EXHAUSTED,
        grpc.StatusCode.ABORTED,
        grpc.StatusCode.CANCELLED,
    }
)
"""Status codes worth retrying: the peer is down, restarting, overloaded, slow or went away.
Not INTERNAL or UNKNOWN (a server bug answers the same again), nor any caller error."""

_GRPC_RETRY_CODES = ["UNAVAILABLE", "RESOURCE_EXHAUSTED", "ABORTED"]
"""What gRPC's own policy retries (it cannot retry DEADLINE_EXCEEDED: the deadline is gone)."""


def service_config(retry: bool) -> dict[str, object]:
    """Round-robin balancing; with `retry`, wait-for-ready and gRPC's retry policy."""
    config: dict[str, object] = {"loadBalancingConfig": [{"round_robin": {}}]}
    if retry:
        config["methodConfig"] = [
            {
                "name": [{"service": SERVICE}, {"service": VIDEO_SERVICE}],
                "waitForReady": True,
                "retryPolicy": {
                    "maxAttempts": 5,
                    "initialBackoff": "0.1s",
                    "maxBackoff": "2s",
                    "backoffMultiplier": 2,
                    "retryableStatusCodes": _GRPC_RETRY_CODES,
                },
            }
        ]
    return config


def channel_target(addresses: str | Sequence[str]) -> str:
    """One gRPC target for one address, a DNS name, or a list (or comma list) of IP:port
    addresses. A target with a scheme (`dns:///...`, `ipv4:...`) is used as it is."""
    if isinstance(addresses, str):
        if "," not in addresses or addresses.split(":", 1)[0] in ("dns", "ipv4", "ipv6", "unix"):
            return addresses
        addresses = [a.strip() for a in addresses.split(",") if a.strip()]
    addresses = list(addresses)
    if len(addresses) == 1:
        return addresses[0]
    if not addresses:
        raise ValueError("no server addresses given")
    hosts = [a.rsplit(":", 1)[0] for a in addresses]
    if all(h.startswith("[") for h in hosts):
        return "ipv6:" + ",".join(addresses)
    if all(h.replace(".", "").isdigit() or h == "localhost" for h in hosts):
        return "ipv4:" + ",".join(a.replace("localhost", "127.0.0.1") for a in addresses)
    raise ValueError(
        "several addresses must all be IP:port literals; for host names, give one DNS name "
        f"that resolves to every server (round-robin applies). Got {addresses}"
    )


RETRY_BUFFER_HEADROOM_BYTES = 64 * 1024
"""Room in the retry buffer beyond the largest message, for its framing and metadata."""


def channel_options(
    max_message_bytes: int, *, retry: bool = True, max_reconnect_backoff_s: float = 5.0
) -> list[tuple[str, object]]:
    """Channel options shared by the sync and async clients and their video sessions.

    Reconnects back off from 0.25 s to at most `max_reconnect_backoff_s` (gRPC's default cap
    is 120 s), so a client finds a restarted server within seconds, not minutes. gRPC can
    retry a call only while its request still fits the per-call retry buffer (256 KiB by
    default, less than 480x480 frames): the buffer is as large as the largest message sent.
    """
    cap_ms = max(1, int(max_reconnect_backoff_s * 1000))
    return [
        ("grpc.service_config", json.dumps(service_config(retry))),
        ("grpc.enable_retries", int(retry)),
        ("grpc.per_rpc_retry_buffer_size", max_message_bytes + RETRY_BUFFER_HEADROOM_BYTES),
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.initial_reconnect_backoff_ms", min(250, cap_ms)),
        ("grpc.min_reconnect_backoff_ms", min(250, cap_ms)),
        ("grpc.max_reconnect_backoff_ms", cap_ms),
    ]


def channel_credentials(tls: Tls) -> grpc.ChannelCredentials | None:
    """TLS credentials for `tls` (see `Tls`), or None for a plaintext channel."""
    if isinstance(tls, bool):
        return grpc.ssl_channel_credentials() if tls else None
    path = Path(tls)
    try:
        roots = path.read_bytes()
    except OSError as e:
        raise ValueError(f"cannot read the TLS CA file {path}: {e.strerror or e}") from None
    if b"-----BEGIN CERTIFICATE-----" not in roots:
        raise ValueError(f"the TLS CA file {path} holds no PEM certificate")
    return grpc.ssl_channel_credentials(root_certificates=roots)


def auth_metadata(token: str | None) -> tuple[tuple[str, str], ...]:
    """The call metadata that carries `token` (none without one)."""
    if token is None:
        return ()
    if not token or not token.isascii() or not token.isprintable() or token != token.strip():
        raise ValueError("token must be non-empty printable ASCII without surrounding spaces")
    return (("authorization", f"Bearer {token}"),)


def describe(error: grpc.RpcError) -> str:
    """'CODE: details' of a failed call, on one line."""
    code = error.code()
    details = " ".join(str(error.details() or "").split())
    return f"{code.name if code else 'UNKNOWN'}: {details}"
