"""Tokens per role (DESIGN §7): `ingest`, `subscribe`, `admin`.

A request carries its token in `Authorization: Bearer …` or, for browsers' WebSockets that cannot
set headers, in `?token=…`. The admin token is accepted for every role. With no token configured at
all the service is in dev mode: open to loopback clients only (and `serve` refuses to bind
anything but loopback). Missing token → 401, wrong token → 403, both with a JSON reason.
"""

from __future__ import annotations

import enum
import hmac
from collections.abc import Mapping

from service.core.config import Settings, is_loopback


class Scope(enum.StrEnum):
    INGEST = "ingest"
    SUBSCRIBE = "subscribe"
    ADMIN = "admin"


class AuthError(Exception):
    def __init__(self, status: int, reason: str) -> None:
        super().__init__(reason)
        self.status = status
        self.reason = reason


def token_from(headers: Mapping[str, str], query: Mapping[str, str]) -> str | None:
    auth = headers.get("authorization")
    if auth:
        scheme, _, value = auth.partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip()
    return query.get("token") or None


def _tokens_for(settings: Settings, scope: Scope) -> list[str]:
    own = {
        Scope.INGEST: settings.ingest_token,
        Scope.SUBSCRIBE: settings.subscribe_token,
        Scope.ADMIN: settings.admin_token,
    }[scope]
    return [t for t in (own, settings.admin_token) if t]


def authorize(settings: Settings, scope: Scope, token: str | None, client_host: str | None) -> None:
    """Raise AuthError unless the caller may act in `scope`."""
    if not settings.has_tokens:
        if settings.dev_open_loopback and client_host is not None and is_loopback(client_host):
            return
        raise AuthError(403, "no tokens are configured: only loopback clients are served")
    accepted = _tokens_for(settings, scope)
    if token is None:
        raise AuthError(401, f"{scope.value} token required (Authorization: Bearer … or ?token=)")
    if not any(hmac.compare_digest(token.encode(), t.encode()) for t in accepted):
        raise AuthError(403, f"token not valid for {scope.value}")
    return


def check_bind(settings: Settings) -> None:
    """`serve` refuses a non-loopback bind without tokens (ValueError: a CLI error line)."""
    if not is_loopback(settings.host) and not settings.has_tokens:
        raise ValueError(
            f"refusing to bind {settings.host}: a non-loopback address needs tokens "
            "(set S2STREAM_SUBSCRIBE_TOKEN / S2STREAM_INGEST_TOKEN / S2STREAM_ADMIN_TOKEN "
            "or the config file's *_token keys)"
        )
    if (settings.tls_certfile is None) != (settings.tls_keyfile is None):
        raise ValueError("TLS needs both tls_certfile and tls_keyfile")
