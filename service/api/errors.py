"""The one place where failures become HTTP answers.

Every non-2xx answer of the service has the fixed body of API.md,
``{"error": {"code", "message", "request_id"}}``, whether it comes from a domain
exception (``service.errors``), from FastAPI's request validation, from Starlette's
routing (404, 405), from the middleware (413, 401, 503) or from a bug (500).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.errors import GraspServiceError, ServiceUnavailableError

logger = logging.getLogger(__name__)

#: Error codes of answers that do not come from a domain exception.
CODE_VALIDATION = "invalid_field"
CODE_INTERNAL = "internal_error"
CODE_UNAUTHORIZED = "unauthorized"
CODE_OVERLOADED = "overloaded"
CODE_DEADLINE = "deadline_exceeded"
CODE_MODEL_UNAVAILABLE = "model_unavailable"
_HTTP_CODES = {
    400: "bad_request",
    401: CODE_UNAUTHORIZED,
    404: "not_found",
    405: "method_not_allowed",
    406: "not_acceptable",
    408: "request_timeout",
    413: "payload_too_large",
    415: "unsupported_media_type",
}
#: Pydantic prefixes custom validator messages with this; the field path says enough.
_PYDANTIC_VALUE_ERROR_PREFIX = "Value error, "
#: Leading location parts that name where FastAPI found a value, not the field.
_LOCATION_ROOTS = frozenset({"body", "query", "path", "header", "cookie"})
#: At most this many validation problems are spelled out in one message.
MAX_LISTED_ERRORS = 5
#: Longest request path repeated in a 404/405 message.
MAX_ECHOED_PATH = 200
#: Header carrying the request id, in and out.
REQUEST_ID_HEADER = "X-Request-ID"
UNKNOWN_REQUEST_ID = "unknown"


def request_id_of(scope_state: Mapping[str, Any] | None) -> str:
    """The request id the middleware stored in the request's scope state."""
    if scope_state is None:
        return UNKNOWN_REQUEST_ID
    return str(scope_state.get("request_id", UNKNOWN_REQUEST_ID))


def error_body(code: str, message: str, request_id: str) -> dict[str, Any]:
    """The fixed error body of API.md."""
    return {"error": {"code": code, "message": message, "request_id": request_id}}


def error_response(
    status_code: int,
    code: str,
    message: str,
    request_id: str,
    headers: Mapping[str, str] | None = None,
) -> JSONResponse:
    """A JSON response with the fixed error body and the ``X-Request-ID`` header."""
    all_headers = {REQUEST_ID_HEADER: request_id, **(headers or {})}
    return JSONResponse(
        error_body(code, message, request_id), status_code=status_code, headers=all_headers
    )


def retry_after_header(seconds: float) -> dict[str, str]:
    """``Retry-After`` in whole seconds, at least 1."""
    return {"Retry-After": str(max(1, round(seconds)))}


def format_location(location: Sequence[Any]) -> str:
    """``("body", "intrinsics", "fx")`` → ``intrinsics.fx``; list indices as ``[i]``."""
    parts = list(location)
    if parts and parts[0] in _LOCATION_ROOTS:
        parts = parts[1:]
    text = ""
    for part in parts:
        if isinstance(part, int):
            text += f"[{part}]"
        else:
            text += f".{part}" if text else str(part)
    return text or "body"


def validation_message(errors: Sequence[Mapping[str, Any]]) -> str:
    """One line naming each invalid field and why, e.g. ``intrinsics.fx: Input should be
    greater than 0``."""
    lines = []
    for error in errors[:MAX_LISTED_ERRORS]:
        message = str(error.get("msg", "invalid"))
        if message.startswith(_PYDANTIC_VALUE_ERROR_PREFIX):
            message = message[len(_PYDANTIC_VALUE_ERROR_PREFIX):]
        lines.append(f"{format_location(error.get('loc', ()))}: {message}")
    if len(errors) > MAX_LISTED_ERRORS:
        lines.append(f"and {len(errors) - MAX_LISTED_ERRORS} more")
    return "; ".join(lines) or "request is invalid"


def domain_error_response(exc: GraspServiceError, request_id: str) -> JSONResponse:
    """Map a ``service.errors`` exception to its status, code and headers."""
    headers: dict[str, str] = {}
    if isinstance(exc, ServiceUnavailableError):
        headers.update(retry_after_header(exc.retry_after_s))
    headers.update(getattr(exc, "headers", None) or {})
    if exc.status_code >= 500:
        logger.error("request %s failed: %s (%s)", request_id, exc.message, exc.code)
    return error_response(exc.status_code, exc.code, exc.message, request_id, headers)


def internal_error_response(request_id: str) -> JSONResponse:
    """The 500 of an unexpected exception; the details stay in the server log."""
    return error_response(
        500,
        CODE_INTERNAL,
        f"internal server error; the server log has the details under request id {request_id}",
        request_id,
    )


async def _on_domain_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, GraspServiceError)
    return domain_error_response(exc, request_id_of(request.scope.get("state")))


async def _on_validation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    return error_response(
        422, CODE_VALIDATION, validation_message(exc.errors()),
        request_id_of(request.scope.get("state")),
    )


def _http_error_message(request: Request, exc: StarletteHTTPException) -> str:
    path = request.url.path[:MAX_ECHOED_PATH]
    if exc.status_code == 404:
        return f"{path}: no such endpoint"
    if exc.status_code == 405:
        allowed = (exc.headers or {}).get("Allow", "")
        return f"{path}: method {request.method} is not allowed (allowed: {allowed})"
    return str(exc.detail)


async def _on_http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    code = _HTTP_CODES.get(exc.status_code, f"http_{exc.status_code}")
    return error_response(
        exc.status_code, code, _http_error_message(request, exc),
        request_id_of(request.scope.get("state")), headers=exc.headers,
    )


def install_error_handlers(app: FastAPI) -> None:
    """Register the handlers that give every error the fixed body.

    Unexpected exceptions are not handled here but by ``RequestContextMiddleware``,
    which sits outside the router and answers 500 without re-raising, so the server
    goes on and the access log and metrics still see the request.
    """
    app.add_exception_handler(GraspServiceError, _on_domain_error)
    app.add_exception_handler(RequestValidationError, _on_validation_error)
    app.add_exception_handler(StarletteHTTPException, _on_http_error)
