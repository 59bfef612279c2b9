"""Moved to `tadpole.common.auth` (torch-free; the learner uses it too). Re-exported here."""

from tadpole.common.auth import (
    AUTH_KEY,
    MALFORMED,
    MISSING,
    TOKEN_ENV,
    WRONG,
    TokenInterceptor,
    bearer_reason,
    http_token_guard,
    read_tls_files,
    server_credentials,
    token_matches,
    validate_token,
)

__all__ = [
    "AUTH_KEY",
    "MALFORMED",
    "MISSING",
    "TOKEN_ENV",
    "WRONG",
    "TokenInterceptor",
    "bearer_reason",
    "http_token_guard",
    "read_tls_files",
    "server_credentials",
    "token_matches",
    "validate_token",
]
