"""Domain exceptions of the grasp service.

Code below the HTTP layer raises these; ``service.api.errors`` maps them to status
codes and to the fixed error body in one place. Every exception names the request
field at fault, so the caller can fix the request without reading server logs.
"""

from __future__ import annotations


class GraspServiceError(Exception):
    """Base class. ``code`` is the machine-readable error code of the error body."""

    code = "internal_error"
    status_code = 500

    def __init__(self, message: str, *, field: str | None = None) -> None:
        self.field = field
        self.message = f"{field}: {message}" if field else message
        super().__init__(self.message)


class InvalidFieldError(GraspServiceError):
    """A field is well-formed JSON but its value is unusable (422)."""

    code = "invalid_field"
    status_code = 422


class DecodeError(GraspServiceError):
    """An image could not be decoded (400)."""

    code = "undecodable_image"
    status_code = 400


class PayloadTooLargeError(GraspServiceError):
    """A body or an image exceeds a configured limit (413)."""

    code = "payload_too_large"
    status_code = 413


class UnsupportedMediaTypeError(GraspServiceError):
    """The request's content type is not one the service accepts (415)."""

    code = "unsupported_media_type"
    status_code = 415


class UnknownRequestError(GraspServiceError):
    """No answer was recorded under the request id a call names (404)."""

    code = "unknown_request"
    status_code = 404


class ConflictError(GraspServiceError):
    """The call contradicts what is already recorded (409)."""

    code = "conflict"
    status_code = 409


class ServiceUnavailableError(GraspServiceError):
    """No model can answer yet, or the server is saturated (503)."""

    code = "unavailable"
    status_code = 503

    def __init__(
        self, message: str, *, retry_after_s: float = 1.0, code: str | None = None
    ) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s
        if code is not None:
            self.code = code


class ModelError(GraspServiceError):
    """The model failed while answering a valid request (500)."""

    code = "model_error"
    status_code = 500
