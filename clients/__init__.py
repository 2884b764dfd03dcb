"""Python client SDK of the suction grasp service.

    >>> from clients import GraspClient, intrinsics
    >>> K = intrinsics.from_realsense(depth_profile.get_intrinsics())
    >>> with GraspClient("http://127.0.0.1:8000") as client:
    ...     result = client.predict(depth_u16, K, T_base_cam, top_k=5)
    >>> result.positions  # (N, 3) metres, robot base frame, best first

Depends on numpy, httpx, pydantic, PyYAML and Pillow only, plus the wire schemas
``service.schemas``; it never imports the service's own heavy dependencies.
"""

from clients._core import NO_RETRIES, RetryPolicy, build_predict_request, encode_depth
from clients.async_client import AsyncGraspClient
from clients.errors import (
    APIConnectionError,
    APIError,
    APIResponseError,
    APITimeoutError,
    AuthenticationError,
    BadRequestError,
    ConflictError,
    GraspClientError,
    NotFoundError,
    PayloadTooLargeError,
    PermissionDeniedError,
    RateLimitError,
    RequestTimeoutError,
    ServerError,
    ServiceUnavailableError,
    UnsupportedMediaTypeError,
    ValidationError,
)
from clients.fallback import FallbackOutcome, PickAttempt, apick_with_fallback, pick_with_fallback
from clients.sync_client import GraspClient
from clients.types import PredictResult, grasp_pose_matrix
from service.schemas import ExcludeRegion, Grasp, Intrinsics, Workspace

__all__ = [
    "APIConnectionError",
    "APIError",
    "APIResponseError",
    "APITimeoutError",
    "AsyncGraspClient",
    "AuthenticationError",
    "BadRequestError",
    "ConflictError",
    "ExcludeRegion",
    "FallbackOutcome",
    "Grasp",
    "GraspClient",
    "GraspClientError",
    "Intrinsics",
    "NO_RETRIES",
    "NotFoundError",
    "PayloadTooLargeError",
    "PermissionDeniedError",
    "PickAttempt",
    "PredictResult",
    "RateLimitError",
    "RequestTimeoutError",
    "RetryPolicy",
    "ServerError",
    "ServiceUnavailableError",
    "UnsupportedMediaTypeError",
    "ValidationError",
    "Workspace",
    "apick_with_fallback",
    "build_predict_request",
    "encode_depth",
    "grasp_pose_matrix",
    "pick_with_fallback",
]
