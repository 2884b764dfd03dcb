"""Typed exceptions of the client SDK.

Every answer of the service other than 2xx becomes an :class:`APIError` subclass
chosen by status code, carrying the fixed error body of the API contract
(``{"error": {"code", "message", "request_id"}}``). Failures to reach the service
at all are :class:`APIConnectionError` (and :class:`APITimeoutError` for timeouts).
Catch :class:`GraspClientError` to handle everything this SDK raises.
"""

from __future__ import annotations


class GraspClientError(Exception):
    """Base class of every exception the client raises."""


class APIError(GraspClientError):
    """The service answered with a non-2xx status.

    Attributes:
        status_code: HTTP status of the answer.
        code: machine-readable error code from the body (``"http_<status>"`` when the
            body was not the fixed error shape).
        message: human-readable message; the service names the offending field in it.
        request_id: the service's request id (from the body or the ``X-Request-ID``
            header), or ``None`` when the answer carried none.
        retry_after_s: seconds the service asked the caller to wait (``Retry-After``),
            or ``None``.
    """

    def __init__(
        self,
        status_code: int,
        code: str,
        message: str,
        request_id: str | None = None,
        *,
        retry_after_s: float | None = None,
    ) -> None:
        self.status_code = status_code
        self.code = code
        self.message = message
        self.request_id = request_id
        self.retry_after_s = retry_after_s
        super().__init__(self._describe())

    def _describe(self) -> str:
        text = f"{self.status_code} {self.code}: {self.message}"
        if self.request_id:
            text += f" (request id {self.request_id})"
        return text


class BadRequestError(APIError):
    """400: the request could not be decoded (e.g. an undecodable image)."""


class AuthenticationError(APIError):
    """401: missing or wrong API key."""


class PermissionDeniedError(APIError):
    """403: the API key is not allowed to do this."""


class NotFoundError(APIError):
    """404: no such endpoint or model, or (``code == "unknown_request"``) no answer
    recorded under the request id a feedback report names."""


class RequestTimeoutError(APIError):
    """408: the service gave up waiting for the request body (retried)."""


class ConflictError(APIError):
    """409: the feedback contradicts an outcome already reported for that grasp."""


class PayloadTooLargeError(APIError):
    """413: the body or the image exceeds the service's limits."""


class UnsupportedMediaTypeError(APIError):
    """415: the content type is not one the service accepts."""


class ValidationError(APIError):
    """422: a field is invalid; ``message`` names it and says why."""


class RateLimitError(APIError):
    """429: too many requests (retried, honouring ``Retry-After``)."""


class ServerError(APIError):
    """5xx: the service failed. Not retried, except :class:`ServiceUnavailableError`."""


class ServiceUnavailableError(ServerError):
    """503: no model loaded yet or the server is saturated (retried)."""


class APIConnectionError(GraspClientError):
    """The service could not be reached, or the connection broke mid-request."""


class APITimeoutError(APIConnectionError):
    """The request did not complete within the configured timeout."""


class APIResponseError(GraspClientError):
    """A 2xx answer whose body does not match the expected schema."""


#: Exception class for each status code with a dedicated type.
STATUS_ERRORS: dict[int, type[APIError]] = {
    400: BadRequestError,
    401: AuthenticationError,
    403: PermissionDeniedError,
    404: NotFoundError,
    408: RequestTimeoutError,
    409: ConflictError,
    413: PayloadTooLargeError,
    415: UnsupportedMediaTypeError,
    422: ValidationError,
    429: RateLimitError,
    503: ServiceUnavailableError,
}


def error_class_for_status(status_code: int) -> type[APIError]:
    """Return the exception class for an HTTP status (``ServerError`` for other 5xx)."""
    if status_code in STATUS_ERRORS:
        return STATUS_ERRORS[status_code]
    if status_code >= 500:
        return ServerError
    return APIError
