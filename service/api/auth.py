"""API-key authentication (off unless ``Settings.auth_enabled``).

A key comes as ``Authorization: Bearer <key>`` or ``X-API-Key: <key>``. It is compared
with every configured key using ``hmac.compare_digest`` and without stopping at the
first match, so the time taken says nothing about which key, or how much of one, was
right. Every refusal has the same 401 message whatever was wrong (no header, wrong
scheme, unknown key). The check runs as middleware, before any body is read, so an
unauthenticated caller cannot make the server parse a large upload.

``/docs`` and ``/openapi.json`` stay open; ``/healthz``, ``/readyz`` and ``/metrics``
are open unless ``Settings.auth_health`` is set (orchestrator probes and Prometheus
usually cannot send keys).
"""

from __future__ import annotations

import hmac
from collections.abc import Iterable

from starlette.datastructures import Headers
from starlette.types import ASGIApp, Receive, Scope, Send

from service.api.errors import CODE_UNAUTHORIZED, error_response, request_id_of
from service.api.metrics import ServiceMetrics

API_KEY_HEADER = "X-API-Key"
BEARER_PREFIX = "bearer "
#: Always reachable without a key: the documentation.
DOC_PATHS = frozenset({"/docs", "/docs/oauth2-redirect", "/redoc", "/openapi.json"})
#: Path prefixes always reachable without a key: the documentation's assets and the
#: viewer's page and static files (a browser cannot send a key header when it loads a
#: page; the viewer sends the key it is given with each API call).
OPEN_PREFIXES = ("/docs/assets/", "/viewer/static/")
#: Reachable without a key unless ``auth_health`` is set.
PROBE_PATHS = frozenset({"/healthz", "/readyz", "/metrics"})
UNAUTHORIZED_MESSAGE = (
    "a valid API key is required: send 'Authorization: Bearer <key>' or 'X-API-Key: <key>'"
)
WWW_AUTHENTICATE = 'Bearer realm="suction-grasp"'
REJECT_REASON = "unauthorized"


def presented_key(headers: Headers) -> bytes | None:
    """The key a request presents, from ``Authorization: Bearer`` or ``X-API-Key``."""
    authorization = headers.get("authorization")
    if authorization is not None and authorization[: len(BEARER_PREFIX)].lower() == BEARER_PREFIX:
        return authorization[len(BEARER_PREFIX):].strip().encode("utf-8")
    api_key = headers.get(API_KEY_HEADER)
    if api_key is not None:
        return api_key.strip().encode("utf-8")
    return None


def key_matches(candidate: bytes, keys: Iterable[bytes]) -> bool:
    """Whether ``candidate`` equals one of ``keys``, comparing against every key."""
    matched = False
    for key in keys:
        matched |= hmac.compare_digest(candidate, key)
    return matched


def _is_open_prefix(path: str) -> bool:
    return path == "/viewer" or path.startswith(OPEN_PREFIXES)


class ApiKeyMiddleware:
    """Answers 401 to requests without a valid key on protected paths."""

    def __init__(
        self,
        app: ASGIApp,
        *,
        api_keys: Iterable[str],
        protect_probes: bool,
        metrics: ServiceMetrics,
    ) -> None:
        self.app = app
        self.keys = tuple(key.encode("utf-8") for key in api_keys)
        if not self.keys:
            raise ValueError("ApiKeyMiddleware needs at least one key")
        self.open_paths = DOC_PATHS if protect_probes else DOC_PATHS | PROBE_PATHS
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "")
        if scope["type"] != "http" or path in self.open_paths or _is_open_prefix(path):
            await self.app(scope, receive, send)
            return
        candidate = presented_key(Headers(scope=scope))
        if candidate is not None and key_matches(candidate, self.keys):
            await self.app(scope, receive, send)
            return
        self.metrics.reject(REJECT_REASON)
        response = error_response(
            401, CODE_UNAUTHORIZED, UNAUTHORIZED_MESSAGE, request_id_of(scope.get("state")),
            headers={"WWW-Authenticate": WWW_AUTHENTICATE},
        )
        await response(scope, receive, send)
