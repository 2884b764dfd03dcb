"""Request body limits, enforced while the body is read: size and time.

A declared ``Content-Length`` over the limit is refused with 413 before a single body
byte is read. A body without a length (chunked) or one that lies about it is counted as
it arrives, and the first chunk past the limit aborts the read with 413, so at most
``max_body_bytes`` plus one chunk is ever held in memory. A body still arriving when
the request's deadline (``request_timeout_s`` from arrival) passes is refused with 408
``request_timeout``, so a slow upload cannot hold a connection and its buffer forever.
"""

from __future__ import annotations

import time

import anyio
from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.context import STATE_STARTED
from service.api.errors import error_response, request_id_of
from service.api.metrics import ServiceMetrics
from service.errors import DecodeError, GraspServiceError, PayloadTooLargeError

REJECT_REASON = "body_too_large"
REJECT_REASON_SLOW = "body_timeout"


#: The rest of an over-limit body is never read, so the connection cannot be reused.
CLOSE_CONNECTION = {"Connection": "close"}


class BodyTooLargeError(PayloadTooLargeError):
    """Raised from ``receive`` when the body grows past the limit."""

    headers = CLOSE_CONNECTION


class BodyReadTimeoutError(GraspServiceError):
    """The body had not arrived when the request's deadline passed (408)."""

    code = "request_timeout"
    status_code = 408
    headers = CLOSE_CONNECTION


class BodyLimitMiddleware:
    """Refuses bodies over ``max_body_bytes`` (413) or slower than ``read_timeout_s``
    from the request's arrival (408)."""

    def __init__(self, app: ASGIApp, *, max_body_bytes: int, read_timeout_s: float,
                 metrics: ServiceMetrics) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.read_timeout_s = read_timeout_s
        self.metrics = metrics

    def _too_slow(self) -> BodyReadTimeoutError:
        self.metrics.reject(REJECT_REASON_SLOW)
        return BodyReadTimeoutError(
            f"the request body did not arrive within {self.read_timeout_s:g} s", field="body"
        )

    def _too_large(self, size: str) -> BodyTooLargeError:
        return BodyTooLargeError(
            f"request body of {size} exceeds the limit of {self.max_body_bytes} bytes",
            field="body",
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request_id = request_id_of(scope.get("state"))
        declared = Headers(scope=scope).get("content-length")
        if declared is not None:
            try:
                length = int(declared)
                if length < 0:
                    raise ValueError(declared)
            except ValueError:
                invalid = DecodeError("is not a valid length", field="Content-Length")
                await error_response(400, invalid.code, invalid.message, request_id)(
                    scope, receive, send
                )
                return
            if length > self.max_body_bytes:
                self.metrics.reject(REJECT_REASON)
                too_large = self._too_large(f"{length} bytes")
                await error_response(413, too_large.code, too_large.message, request_id,
                                     headers=CLOSE_CONNECTION)(scope, receive, send)
                return

        received = 0
        started = False
        arrived = (scope.get("state") or {}).get(STATE_STARTED, time.monotonic())
        read_deadline = arrived + self.read_timeout_s

        async def counting_receive() -> Message:
            nonlocal received
            remaining = read_deadline - time.monotonic()
            if remaining <= 0.0:
                raise self._too_slow()
            try:
                with anyio.fail_after(remaining):
                    message = await receive()
            except TimeoutError:
                raise self._too_slow() from None
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_body_bytes:
                    self.metrics.reject(REJECT_REASON)
                    raise self._too_large(f"more than {self.max_body_bytes} bytes")
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except (BodyTooLargeError, BodyReadTimeoutError) as exc:
            if started:
                raise
            await error_response(exc.status_code, exc.code, exc.message, request_id,
                                 headers=CLOSE_CONNECTION)(scope, receive, send)
