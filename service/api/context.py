"""Request context: request id, timing, the access-log line, request metrics, last-resort 500.

This pure ASGI middleware is the outermost of the service's own, so every answer
(including 401/413 from the inner middleware and 404s) carries ``X-Request-ID`` and is
counted and logged once. An exception nothing else handled is logged with its
traceback and answered with a 500 in the fixed error body; it is not re-raised, so the
server goes on serving.
"""

from __future__ import annotations

import logging
import re
import time
import uuid
from typing import Any

from starlette.datastructures import Headers, MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.errors import REQUEST_ID_HEADER, internal_error_response
from service.api.metrics import UNMATCHED_ROUTE, ServiceMetrics

logger = logging.getLogger(__name__)
access_logger = logging.getLogger("service.api.access")

#: A caller's request id is echoed only when it looks like one (no header injection,
#: no log forging, bounded length); otherwise a fresh one is generated.
_SANE_REQUEST_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._:\-]{0,127}$")
#: Probe routes are logged at DEBUG so that kubelet and Prometheus don't flood the log.
QUIET_ROUTES = frozenset({"/healthz", "/readyz", "/metrics"})
_MS_PER_S = 1000.0
#: Status recorded when no response was ever started (the client went away first),
#: after the convention of nginx.
STATUS_CLIENT_CLOSED = 499

# Keys of the request's scope state shared with routes and other middleware.
STATE_REQUEST_ID = "request_id"
STATE_STARTED = "started_monotonic"
#: Per-request facts a route adds for the access log (policy, model_version, num_points).
STATE_LOG_FIELDS = "log_fields"


def sane_request_id(value: str | None) -> str | None:
    """``value`` when it is an acceptable request id, else ``None``."""
    if value is not None and _SANE_REQUEST_ID.match(value):
        return value
    return None


def new_request_id() -> str:
    """A fresh random request id (32 hex digits)."""
    return uuid.uuid4().hex


class RequestContextMiddleware:
    """Assigns the request id and records every request's outcome."""

    def __init__(self, app: ASGIApp, *, metrics: ServiceMetrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.monotonic()
        request_id = sane_request_id(Headers(scope=scope).get(REQUEST_ID_HEADER)) \
            or new_request_id()
        state: dict[str, Any] = scope.setdefault("state", {})
        state[STATE_REQUEST_ID] = request_id
        state[STATE_STARTED] = started
        state[STATE_LOG_FIELDS] = {}
        outcome = {"status": STATUS_CLIENT_CLOSED, "started": False}

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                outcome["status"] = message["status"]
                outcome["started"] = True
                MutableHeaders(scope=message)[REQUEST_ID_HEADER] = request_id
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        except Exception:
            logger.exception("unhandled error while answering request %s", request_id)
            if outcome["started"]:
                raise  # half-sent response: only the server can close the connection
            await internal_error_response(request_id)(scope, receive, send_with_id)
        finally:
            self._record(scope, request_id, int(outcome["status"]), time.monotonic() - started)

    def _record(self, scope: Scope, request_id: str, status: int, latency_s: float) -> None:
        route = scope.get("route")
        route_path = getattr(route, "path", None) or UNMATCHED_ROUTE
        method = scope.get("method", "")
        self.metrics.observe_request(route_path, method, status, latency_s)
        fields: dict[str, Any] = {
            "request_id": request_id,
            "method": method,
            "path": scope.get("path", ""),
            "route": route_path,
            "status": status,
            "latency_ms": round(latency_s * _MS_PER_S, 2),
            **scope.get("state", {}).get(STATE_LOG_FIELDS, {}),
        }
        level = logging.DEBUG if route_path in QUIET_ROUTES and status < 400 else logging.INFO
        access_logger.log(
            level, "%s %s %d %.1f ms", method, fields["path"], status, fields["latency_ms"],
            extra={"fields": fields},
        )
