"""The pure core of the client SDK, shared by the sync and async shells.

Nothing here performs I/O: it encodes depth images, builds and validates the request
body, parses answers into typed results, maps error answers to typed exceptions and
decides when and how long to wait before a retry. The shells in ``sync_client`` and
``async_client`` only send what this module builds and sleep for as long as it says.
"""

from __future__ import annotations

import base64
import datetime
import email.utils
import io
import json
import logging
import math
import time
import urllib.parse
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any, Literal, TypedDict, TypeVar

import httpx
import numpy as np
import pydantic
from PIL import Image

from clients.errors import (
    APIConnectionError,
    APIError,
    APIResponseError,
    APITimeoutError,
    error_class_for_status,
)
from clients.types import PredictResult
from service.schemas import (
    DEFAULT_DEPTH_SCALE,
    DEFAULT_TOP_K,
    DepthImage,
    ExcludeRegion,
    FailureReason,
    FeedbackRequest,
    Grasp,
    Intrinsics,
    PredictRequest,
    PredictResponse,
    ScorePoint,
    ScoreRequest,
    ScoreResponse,
    Workspace,
)

logger = logging.getLogger(__name__)

# --------------------------------------------------------------------------- wire constants

PREDICT_PATH = "/v1/predict"
SCORE_PATH = "/v1/score"
HEALTH_PATH = "/healthz"
READY_PATH = "/readyz"
MODELS_PATH = "/v1/models"
FEEDBACK_PATH = "/v1/feedback"
FEEDBACK_STATS_PATH = "/v1/feedback/stats"
REQUESTS_PATH = "/v1/requests"

#: Where ``make serve`` listens by default.
DEFAULT_BASE_URL = "http://127.0.0.1:8000"
#: Seconds for one attempt (connect, read, write and pool each).
DEFAULT_TIMEOUT_S = 30.0

REQUEST_ID_HEADER = "X-Request-ID"
RETRY_AFTER_HEADER = "Retry-After"
JSON_CONTENT_TYPE = "application/json"

#: Statuses worth repeating: the request was fine, the server was not ready for it.
RETRY_STATUSES: frozenset[int] = frozenset({408, 429, 503})

#: Longest excerpt of a non-JSON error body quoted in an exception message.
MAX_ERROR_TEXT_CHARS = 500

#: zlib level of PNG depth: level 1 encodes a 640x480 frame about 3x faster than
#: Pillow's default 6 for ~20 % more bytes, a good trade on a robot's LAN.
PNG_COMPRESS_LEVEL = 1

#: Value written into the 16-bit PNG of a mask for "may be grasped".
MASK_ON_VALUE = np.iinfo(np.uint16).max

#: Square matrix size of a homogeneous rigid transform.
HOMOGENEOUS_SIZE = 4

DepthEncoding = Literal["png", "npy", "raw"]
_ModelT = TypeVar("_ModelT", bound=pydantic.BaseModel)


def _client_version() -> str:
    try:
        return metadata.version("suction-grasp")
    except metadata.PackageNotFoundError:
        return "0+unknown"


USER_AGENT = f"suction-grasp-client/{_client_version()}"

# --------------------------------------------------------------------------- depth encoding


def _as_image_2d(array: Any, name: str) -> np.ndarray:
    image = np.asarray(array)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (H, W) array, got shape {image.shape}")
    if image.size == 0:
        raise ValueError(f"{name} is empty (shape {image.shape})")
    return image


def _to_uint16(image: np.ndarray, name: str) -> np.ndarray:
    if image.dtype == np.uint16:
        return image
    if image.dtype.kind not in "iu":
        raise TypeError(f"{name} must be an integer array to become uint16, got {image.dtype}")
    limits = np.iinfo(np.uint16)
    low, high = int(image.min()), int(image.max())
    if low < limits.min or high > limits.max:
        raise ValueError(f"{name} values {low}..{high} do not fit uint16")
    return image.astype(np.uint16)


def encode_png16(image_u16: np.ndarray) -> bytes:
    """Encode a (H, W) uint16 array as a 16-bit grayscale PNG."""
    little_endian = np.ascontiguousarray(image_u16, dtype="<u2")
    buffer = io.BytesIO()
    Image.fromarray(little_endian).save(buffer, format="PNG", compress_level=PNG_COMPRESS_LEVEL)
    return buffer.getvalue()


def encode_npy(image: np.ndarray) -> bytes:
    """Encode a (H, W) array as a little-endian NumPy ``.npy`` file (no pickle)."""
    buffer = io.BytesIO()
    np.save(
        buffer, np.ascontiguousarray(image, dtype=image.dtype.newbyteorder("<")), allow_pickle=False
    )
    return buffer.getvalue()


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def encode_depth(
    depth: Any,
    *,
    encoding: DepthEncoding | None = None,
    scale: float | None = None,
) -> DepthImage:
    """Encode a depth image for the wire.

    Args:
        depth: (H, W) array. ``uint16`` (or another integer type whose values fit):
            ``scale`` metres per unit, default 0.001 (millimetres). Floating point:
            metres, sent as float32; a ``scale`` other than 1 converts to metres here.
            0, NaN and inf mean "no reading".
        encoding: ``"png"`` (16-bit PNG, uint16 only), ``"npy"`` or ``"raw"``.
            Default: PNG for integer depth (lossless and smallest), NPY for float.
        scale: metres per unit, see ``depth``.

    Returns:
        The ``depth`` field of the request.
    """
    image = _as_image_2d(depth, "depth")
    dtype: Literal["uint16", "float32"]
    if image.dtype.kind == "f":
        depth_m = image.astype(np.float32)
        if scale is not None and scale != 1.0:
            depth_m = depth_m * np.float32(scale)
        chosen = encoding or "npy"
        if chosen == "png":
            raise ValueError("PNG carries uint16 depth only; send float depth as 'npy' or 'raw'")
        payload, dtype, wire_scale = depth_m, "float32", 1.0
    elif image.dtype.kind in "iu":
        payload = _to_uint16(image, "depth")
        chosen = encoding or "png"
        dtype, wire_scale = "uint16", DEFAULT_DEPTH_SCALE if scale is None else float(scale)
    else:
        raise TypeError(f"depth must be an integer or float array, got dtype {image.dtype}")

    height, width = payload.shape
    if chosen == "png":
        return DepthImage(encoding="png", data=_b64(encode_png16(payload)), scale=wire_scale)
    if chosen == "npy":
        return DepthImage(encoding="npy", data=_b64(encode_npy(payload)), scale=wire_scale)
    if chosen == "raw":
        raw = np.ascontiguousarray(payload, dtype=payload.dtype.newbyteorder("<")).tobytes()
        return DepthImage(
            encoding="raw",
            data=_b64(raw),
            scale=wire_scale,
            dtype=dtype,
            width=width,
            height=height,
        )
    raise ValueError(f"unknown depth encoding {chosen!r}; use 'png', 'npy' or 'raw'")


def decode_depth(image: DepthImage) -> np.ndarray:
    """Decode the ``depth`` field back into its (H, W) uint16 or float32 array.

    The inverse of :func:`encode_depth`; the service has its own hardened decoder.
    """
    data = base64.b64decode(image.data, validate=True)
    if image.encoding == "png":
        with Image.open(io.BytesIO(data)) as png:
            return np.asarray(png).astype(np.uint16)
    if image.encoding == "npy":
        return np.load(io.BytesIO(data), allow_pickle=False)
    dtype = np.dtype("<u2" if image.dtype == "uint16" else "<f4")
    return np.frombuffer(data, dtype=dtype).reshape(image.height or 0, image.width or 0)


def encode_mask(mask: Any, shape: tuple[int, int]) -> str:
    """Encode an ROI mask (H, W), nonzero = may be grasped, as a base64 16-bit PNG.

    A string is taken as already encoded (base64 PNG or NPY) and passed through.
    """
    if isinstance(mask, str):
        return mask
    image = _as_image_2d(mask, "mask")
    if image.shape != shape:
        raise ValueError(f"mask shape {image.shape} differs from the depth image's {shape}")
    on = image.astype(bool)
    return _b64(encode_png16(np.where(on, MASK_ON_VALUE, 0).astype(np.uint16)))


# --------------------------------------------------------------------------- request building


def matrix_to_list(T: Any, name: str = "camera_to_base") -> list[list[float]]:
    """A (4, 4) array-like as a nested list of floats, checked for shape and finiteness."""
    matrix = np.asarray(T, dtype=np.float64)
    if matrix.shape != (HOMOGENEOUS_SIZE, HOMOGENEOUS_SIZE):
        raise ValueError(f"{name} must be a 4x4 matrix, got shape {matrix.shape}")
    if not np.all(np.isfinite(matrix)):
        raise ValueError(f"{name} must be finite")
    return matrix.tolist()


def _vec(values: Any, size: int, name: str) -> list[float]:
    vector = np.asarray(values, dtype=np.float64).reshape(-1)
    if vector.shape != (size,):
        raise ValueError(f"{name} must have {size} numbers, got {vector.shape[0]}")
    return vector.tolist()


def as_intrinsics(intrinsics: Intrinsics | Mapping[str, Any]) -> Intrinsics:
    """Coerce a mapping with fx, fy, cx, cy, width, height (and skew) to the schema."""
    if isinstance(intrinsics, Intrinsics):
        return intrinsics
    if isinstance(intrinsics, Mapping):
        return Intrinsics.model_validate(dict(intrinsics))
    raise TypeError(
        "intrinsics must be service.schemas.Intrinsics or a mapping; build one from a "
        "CameraInfo, a RealSense object or a K matrix with clients.intrinsics"
    )


def as_exclude_regions(
    regions: Iterable[ExcludeRegion | Mapping[str, Any] | tuple[Sequence[float], float]] | None,
) -> list[ExcludeRegion]:
    """Exclude regions from schema objects, mappings or ``(position, radius)`` pairs."""
    result: list[ExcludeRegion] = []
    for region in regions or ():
        if isinstance(region, ExcludeRegion):
            result.append(region)
        elif isinstance(region, Mapping):
            result.append(ExcludeRegion.model_validate(dict(region)))
        else:
            position, radius = region
            result.append(
                ExcludeRegion(position=_vec(position, 3, "exclude.position"), radius=float(radius))
            )
    return result


def as_workspace(
    workspace: Workspace | Mapping[str, Any] | tuple[Sequence[float], Sequence[float]] | None,
) -> Workspace | None:
    """A workspace box from the schema, a ``{"min", "max"}`` mapping or a ``(min, max)`` pair."""
    if workspace is None or isinstance(workspace, Workspace):
        return workspace
    if isinstance(workspace, Mapping):
        return Workspace.model_validate(dict(workspace))
    low, high = workspace
    return Workspace(min=_vec(low, 3, "workspace.min"), max=_vec(high, 3, "workspace.max"))


def build_predict_request(
    depth: Any,
    intrinsics: Intrinsics | Mapping[str, Any],
    camera_to_base: Any = None,
    *,
    encoding: DepthEncoding | None = None,
    scale: float | None = None,
    top_k: int = DEFAULT_TOP_K,
    policy: Literal["learned", "analytic"] | None = None,
    model: str | None = None,
    mask: Any = None,
    workspace: Any = None,
    depth_range: Sequence[float] | None = None,
    min_separation: float | None = None,
    exclude: Iterable[Any] | None = None,
    max_approach_angle_deg: float | None = None,
    approach_axis: Sequence[float] | None = None,
    cup_radius: float | None = None,
) -> PredictRequest:
    """Build and validate the body of ``POST /v1/predict``.

    Args:
        depth: (H, W) depth image, see :func:`encode_depth`.
        intrinsics: pinhole intrinsics in pixels; width and height must match ``depth``.
        camera_to_base: (4, 4) T with p_base = T @ p_camera, metres. ``None``: identity,
            the service then answers in the camera frame.
        encoding, scale: see :func:`encode_depth`.
        top_k .. cup_radius: the request options of the API contract; ``exclude`` takes
            :class:`ExcludeRegion`, mappings or ``(position, radius)`` pairs (base frame,
            metres), ``workspace`` a schema, mapping or ``(min, max)`` pair.

    Raises:
        ValueError: (including ``pydantic.ValidationError``) for a request the schema
            rejects, before anything is sent.
    """
    intrinsics = as_intrinsics(intrinsics)
    depth_image = encode_depth(depth, encoding=encoding, scale=scale)
    shape = _as_image_2d(depth, "depth").shape
    if (intrinsics.height, intrinsics.width) != shape:
        raise ValueError(
            f"intrinsics size {intrinsics.width}x{intrinsics.height} (width x height) differs "
            f"from the depth image's {shape[1]}x{shape[0]}"
        )
    fields: dict[str, Any] = {
        "depth": depth_image,
        "intrinsics": intrinsics,
        "top_k": top_k,
        "policy": policy,
        "model": model,
        "workspace": as_workspace(workspace),
        "min_separation": min_separation,
        "exclude": as_exclude_regions(exclude),
        "max_approach_angle_deg": max_approach_angle_deg,
        "cup_radius": cup_radius,
    }
    if camera_to_base is not None:
        fields["camera_to_base"] = matrix_to_list(camera_to_base)
    if mask is not None:
        fields["mask"] = encode_mask(mask, shape)
    if depth_range is not None:
        fields["depth_range"] = _vec(depth_range, 2, "depth_range")
    if approach_axis is not None:
        fields["approach_axis"] = _vec(approach_axis, 3, "approach_axis")
    return PredictRequest(**fields)


def build_feedback_request(
    result: PredictResult | PredictResponse | str,
    rank: int | Grasp,
    *,
    success: bool | None = None,
    outcome: Literal["success", "failure"] | None = None,
    reason: FailureReason | None = None,
    vacuum: float | None = None,
    robot: str | None = None,
    tried_at: datetime.datetime | None = None,
) -> FeedbackRequest:
    """Build and validate the body of ``POST /v1/feedback``.

    Args:
        result: the prediction the grasp came from (or its request id).
        rank: the rank of the grasp that was tried, or the grasp itself.
        success: whether the pick held; or give ``outcome`` instead.
        reason, vacuum, robot, tried_at: the optional fields of the API contract
            (``tried_at`` defaults to when the service receives the report).

    Raises:
        ValueError: (including ``pydantic.ValidationError``) before anything is sent.
    """
    if (success is None) == (outcome is None):
        raise ValueError("give exactly one of success=True/False or outcome=...")
    if success is not None:
        outcome = "success" if success else "failure"
    assert outcome is not None
    if isinstance(result, PredictResult | PredictResponse):
        request_id = result.request_id
    else:
        request_id = str(result)
    return FeedbackRequest(
        request_id=request_id, rank=rank.rank if isinstance(rank, Grasp) else int(rank),
        outcome=outcome, reason=reason, vacuum=vacuum, robot=robot, tried_at=tried_at,
    )


def serialize_feedback(request: FeedbackRequest) -> bytes:
    """JSON bytes of a feedback report; unset optional fields are left out."""
    return request.model_dump_json(exclude_none=True).encode("utf-8")


def feedback_stats_path(
    *,
    since: datetime.datetime | None = None,
    until: datetime.datetime | None = None,
    model: str | None = None,
    version: str | None = None,
    policy: Literal["learned", "analytic"] | None = None,
) -> str:
    """``/v1/feedback/stats`` with the given filters as its query."""
    query: dict[str, str] = {}
    for name, value in (("since", since), ("until", until)):
        if value is not None:
            query[name] = value.isoformat()
    for name, text in (("model", model), ("version", version), ("policy", policy)):
        if text is not None:
            query[name] = text
    return f"{FEEDBACK_STATS_PATH}?{urllib.parse.urlencode(query)}" if query else \
        FEEDBACK_STATS_PATH


def recorded_answer_path(request_id: str) -> str:
    """``/v1/requests/{request_id}``, the id escaped for the path."""
    return f"{REQUESTS_PATH}/{urllib.parse.quote(request_id, safe='')}"


def as_score_points(
    points: Iterable[Any] | None = None,
    *,
    pixels: Any = None,
    positions: Any = None,
    approaches: Any = None,
) -> list[ScorePoint]:
    """The queries of a score request: ``points`` (:class:`ScorePoint` or mappings with
    ``pixel`` / ``position`` / ``approach``), then ``pixels`` (M, 2) [u, v] and
    ``positions`` (M, 3) metres in the answer's frame; ``approaches`` (M, 3), when given,
    go with ``pixels`` or ``positions`` (whichever was given) row by row."""
    out = [p if isinstance(p, ScorePoint) else ScorePoint.model_validate(dict(p))
           for p in (points or ())]
    given = []
    if pixels is not None:
        given = [{"pixel": _vec(row, 2, "pixels")} for row in np.asarray(pixels, float)
                 .reshape(-1, 2)]
    if positions is not None:
        if given:
            raise ValueError("give pixels or positions, not both (use points= to mix)")
        given = [{"position": _vec(row, 3, "positions")} for row in np.asarray(positions, float)
                 .reshape(-1, 3)]
    if approaches is not None:
        rows = np.asarray(approaches, float).reshape(-1, 3)
        if len(rows) != len(given):
            raise ValueError(f"{len(rows)} approaches for {len(given)} pixels/positions")
        for query, row in zip(given, rows, strict=True):
            query["approach"] = _vec(row, 3, "approaches")
    return out + [ScorePoint.model_validate(q) for q in given]


def build_score_request(
    depth: Any,
    intrinsics: Intrinsics | Mapping[str, Any],
    camera_to_base: Any = None,
    points: Iterable[Any] | None = None,
    *,
    pixels: Any = None,
    positions: Any = None,
    approaches: Any = None,
    encoding: DepthEncoding | None = None,
    scale: float | None = None,
    model: str | None = None,
    mask: Any = None,
    workspace: Any = None,
    depth_range: Sequence[float] | None = None,
    cup_radius: float | None = None,
    include_scene: bool = False,
) -> ScoreRequest:
    """Build and validate the body of ``POST /v1/score`` (see :func:`as_score_points` for
    the queries, :func:`build_predict_request` for the frame and options)."""
    base = build_predict_request(
        depth, intrinsics, camera_to_base, encoding=encoding, scale=scale, model=model,
        mask=mask, workspace=workspace, depth_range=depth_range, cup_radius=cup_radius)
    fields = {name: getattr(base, name) for name in base.model_fields_set
              if name in ScoreRequest.model_fields and name not in ("top_k", "policy")}
    fields["depth"] = base.depth
    return ScoreRequest(
        **fields,
        points=as_score_points(points, pixels=pixels, positions=positions,
                               approaches=approaches),
        include_scene=include_scene,
    )


def encode_score_body(
    depth: Any,
    intrinsics: Intrinsics | Mapping[str, Any],
    camera_to_base: Any = None,
    points: Iterable[Any] | None = None,
    **options: Any,
) -> bytes:
    """:func:`build_score_request` as the JSON bytes to POST."""
    request = build_score_request(depth, intrinsics, camera_to_base, points, **options)
    return request.model_dump_json(exclude_none=True).encode("utf-8")


def parse_score_response(response: httpx.Response) -> ScoreResponse:
    """Parse a 200 answer of ``/v1/score``."""
    return parse_model(response, ScoreResponse)


class ScoreKwargs(TypedDict, total=False):
    """Keyword options of ``score``: those of :func:`build_score_request`."""

    pixels: Any
    positions: Any
    approaches: Any
    encoding: DepthEncoding
    scale: float
    model: str
    mask: Any
    workspace: Any
    depth_range: Sequence[float]
    cup_radius: float
    include_scene: bool


class PredictKwargs(TypedDict, total=False):
    """Keyword options of ``predict``: those of :func:`build_predict_request`."""

    encoding: DepthEncoding
    scale: float
    top_k: int
    policy: Literal["learned", "analytic"]
    model: str
    mask: Any
    workspace: Any
    depth_range: Sequence[float]
    min_separation: float
    exclude: Iterable[Any]
    max_approach_angle_deg: float
    approach_axis: Sequence[float]
    cup_radius: float


def serialize_request(request: PredictRequest) -> bytes:
    """JSON bytes of a request; unset optional fields are left out (server defaults)."""
    return request.model_dump_json(exclude_none=True).encode("utf-8")


def encode_predict_body(
    depth: Any,
    intrinsics: Intrinsics | Mapping[str, Any],
    camera_to_base: Any = None,
    **options: Any,
) -> bytes:
    """:func:`build_predict_request` then :func:`serialize_request`: the JSON bytes to POST."""
    return serialize_request(build_predict_request(depth, intrinsics, camera_to_base, **options))


def build_headers(
    *,
    api_key: str | None = None,
    request_id: str | None = None,
    extra: Mapping[str, str] | None = None,
) -> dict[str, str]:
    """Headers of every request: auth (``Authorization: Bearer``), request id, agent."""
    headers = {"Accept": JSON_CONTENT_TYPE, "User-Agent": USER_AGENT}
    if api_key:
        headers["Authorization"] = f"Bearer {api_key}"
    if request_id:
        headers[REQUEST_ID_HEADER] = request_id
    if extra:
        headers.update(extra)
    return headers


# --------------------------------------------------------------------------- response parsing


def parse_model(response: httpx.Response, model: type[_ModelT]) -> _ModelT:
    """Parse a 2xx JSON body into ``model``; unknown fields are ignored."""
    try:
        return model.model_validate_json(response.content)
    except pydantic.ValidationError as exc:
        raise APIResponseError(
            f"{response.request.method} {response.request.url.path} answered "
            f"{response.status_code} with a body that is not a {model.__name__}: {exc}"
        ) from exc


def parse_predict_response(response: httpx.Response) -> PredictResult:
    """Parse a 200 answer of ``/v1/predict`` into a :class:`PredictResult`."""
    return PredictResult(parse_model(response, PredictResponse))


def parse_retry_after(value: str | None, *, now_epoch_s: float | None = None) -> float | None:
    """Seconds to wait from a ``Retry-After`` header (delay-seconds or HTTP-date)."""
    if value is None or not value.strip():
        return None
    text = value.strip()
    try:
        seconds = float(text)
    except ValueError:
        try:
            when = email.utils.parsedate_to_datetime(text)
        except (TypeError, ValueError):
            return None
        now = time.time() if now_epoch_s is None else now_epoch_s
        seconds = when.timestamp() - now
    if not math.isfinite(seconds):
        return None
    return max(seconds, 0.0)


def _describe_fastapi_detail(detail: Any) -> str:
    # Default FastAPI validation bodies are {"detail": [{"loc": [...], "msg": ...}]}.
    if isinstance(detail, list):
        parts = []
        for item in detail:
            if isinstance(item, Mapping):
                loc = ".".join(str(p) for p in item.get("loc", ()) if p != "body")
                parts.append(f"{loc}: {item.get('msg', '')}" if loc else str(item.get("msg", "")))
            else:
                parts.append(str(item))
        return "; ".join(parts)
    return str(detail)


def error_from_response(response: httpx.Response) -> APIError:
    """The typed exception for a non-2xx answer.

    Reads the fixed error body ``{"error": {"code", "message", "request_id"}}``; when the
    body is something else (a proxy's HTML page, FastAPI's ``{"detail": ...}``), the
    code becomes ``"http_<status>"`` and the message quotes what there was.
    """
    status = response.status_code
    code = f"http_{status}"
    message = response.reason_phrase or "error"
    request_id = response.headers.get(REQUEST_ID_HEADER)
    try:
        body = json.loads(response.content) if response.content else None
    except (ValueError, UnicodeDecodeError):
        body = None
        text = response.content.decode("utf-8", errors="replace").strip()
        if text:
            message = text[:MAX_ERROR_TEXT_CHARS]
    if isinstance(body, Mapping):
        error = body.get("error")
        if isinstance(error, Mapping):
            code = str(error.get("code") or code)
            message = str(error.get("message") or message)
            request_id = str(error.get("request_id") or "") or request_id
        elif "detail" in body:
            message = _describe_fastapi_detail(body["detail"])
    retry_after = parse_retry_after(response.headers.get(RETRY_AFTER_HEADER))
    cls = error_class_for_status(status)
    return cls(status, code, message, request_id, retry_after_s=retry_after)


def checked(response: httpx.Response) -> httpx.Response:
    """``response`` if it is 2xx, else raise its typed :class:`APIError`."""
    if not response.is_success:
        raise error_from_response(response)
    return response


def connection_error(exc: httpx.TransportError, url: str) -> APIConnectionError:
    """The typed exception for a transport failure (timeouts become APITimeoutError)."""
    if isinstance(exc, httpx.TimeoutException):
        return APITimeoutError(f"request to {url} timed out: {exc}")
    return APIConnectionError(f"cannot reach {url}: {type(exc).__name__}: {exc}")


# --------------------------------------------------------------------------- retries

#: Transport failures after which the same request is sent again. Predict has no side
#: effects, so repeating it after a broken connection or a timeout is safe.
RETRYABLE_EXCEPTIONS: tuple[type[httpx.TransportError], ...] = (
    httpx.NetworkError,
    httpx.TimeoutException,
    httpx.RemoteProtocolError,
)


@dataclass(frozen=True)
class RetryPolicy:
    """When to send a request again and how long to wait first.

    Retries happen only for ``retry_statuses`` (408, 429, 503) and connection errors,
    never for other 4xx (the request is wrong) or 500 (repeating will not help).
    Wait before retry n (1-based): ``Retry-After`` when the server sent one (capped at
    ``max_retry_after_s``), else ``min(max_backoff_s, initial_backoff_s *
    backoff_multiplier ** (n - 1))`` shortened by a random fraction up to
    ``jitter_fraction`` so that many robots do not retry in lockstep.

    Attributes:
        max_attempts: attempts in all, the first included (1 disables retries).
        total_timeout_s: seconds from the first attempt after which no new attempt
            starts and each attempt's timeout is cut to what is left; ``None``: no limit.
    """

    max_attempts: int = 3
    initial_backoff_s: float = 0.5
    backoff_multiplier: float = 2.0
    max_backoff_s: float = 8.0
    jitter_fraction: float = 0.5
    max_retry_after_s: float = 60.0
    total_timeout_s: float | None = 120.0
    retry_statuses: frozenset[int] = field(default=RETRY_STATUSES)
    retry_on_connection_errors: bool = True

    def __post_init__(self) -> None:
        if self.max_attempts < 1:
            raise ValueError("max_attempts must be at least 1")
        if not 0.0 <= self.jitter_fraction <= 1.0:
            raise ValueError("jitter_fraction must be in [0, 1]")
        if self.initial_backoff_s < 0 or self.max_backoff_s < 0 or self.backoff_multiplier < 1:
            raise ValueError("backoff times must be >= 0 and the multiplier >= 1")
        if self.total_timeout_s is not None and self.total_timeout_s <= 0:
            raise ValueError("total_timeout_s must be positive or None")

    def backoff_s(self, retry_number: int, rng: np.random.Generator) -> float:
        """Seconds to wait before retry ``retry_number`` (1-based) without Retry-After."""
        nominal = min(
            self.max_backoff_s,
            self.initial_backoff_s * self.backoff_multiplier ** (retry_number - 1),
        )
        return nominal * (1.0 - self.jitter_fraction * float(rng.random()))

    def is_retryable_status(self, status_code: int) -> bool:
        return status_code in self.retry_statuses

    def is_retryable_exception(self, exc: BaseException) -> bool:
        return self.retry_on_connection_errors and isinstance(exc, RETRYABLE_EXCEPTIONS)


#: A policy that sends every request exactly once.
NO_RETRIES = RetryPolicy(max_attempts=1)


class RetryState:
    """The retry bookkeeping of one logical call: attempts made and time spent.

    The shells call :meth:`start_attempt` before each send and then
    :meth:`delay_after_response` or :meth:`delay_after_exception`; ``None`` means stop
    and raise, a number means sleep that long and send again.
    """

    def __init__(
        self,
        policy: RetryPolicy,
        rng: np.random.Generator,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.policy = policy
        self._rng = rng
        self._clock = clock
        self._started = clock()
        self.attempts = 0

    def elapsed_s(self) -> float:
        return self._clock() - self._started

    def start_attempt(self) -> None:
        self.attempts += 1

    def attempt_timeout(self, timeout: httpx.Timeout) -> httpx.Timeout:
        """``timeout`` with every phase cut to the time left of ``total_timeout_s``."""
        if self.policy.total_timeout_s is None:
            return timeout
        left = max(self.policy.total_timeout_s - self.elapsed_s(), 0.0)

        def cut(value: float | None) -> float:
            return left if value is None else min(value, left)

        return httpx.Timeout(
            connect=cut(timeout.connect),
            read=cut(timeout.read),
            write=cut(timeout.write),
            pool=cut(timeout.pool),
        )

    def _schedule(self, delay_s: float) -> float | None:
        if self.attempts >= self.policy.max_attempts:
            return None
        total = self.policy.total_timeout_s
        if total is not None and self.elapsed_s() + delay_s >= total:
            return None
        return delay_s

    def delay_after_response(self, response: httpx.Response) -> float | None:
        """Seconds to wait before resending after a non-2xx ``response``, or None."""
        if not self.policy.is_retryable_status(response.status_code):
            return None
        retry_after = parse_retry_after(response.headers.get(RETRY_AFTER_HEADER))
        if retry_after is not None:
            delay = min(retry_after, self.policy.max_retry_after_s)
        else:
            delay = self.policy.backoff_s(self.attempts, self._rng)
        return self._schedule(delay)

    def delay_after_exception(self, exc: BaseException) -> float | None:
        """Seconds to wait before resending after a transport failure, or None."""
        if not self.policy.is_retryable_exception(exc):
            return None
        return self._schedule(self.policy.backoff_s(self.attempts, self._rng))


def as_timeout(timeout: float | httpx.Timeout | None) -> httpx.Timeout:
    """An ``httpx.Timeout`` from seconds (every phase), a Timeout, or None (no limit)."""
    if isinstance(timeout, httpx.Timeout):
        return timeout
    return httpx.Timeout(timeout)


def default_rng(rng: np.random.Generator | None) -> np.random.Generator:
    """The jitter generator: the caller's, or a fresh OS-seeded one."""
    return rng if rng is not None else np.random.default_rng()


# --------------------------------------------------------------------------- client configuration

#: Environment variables read when the caller passes no base URL or API key.
BASE_URL_ENV = "SUCTION_GRASP_URL"
API_KEY_ENV = "SUCTION_GRASP_API_KEY"

#: Seconds between readiness probes in ``wait_until_ready``.
DEFAULT_READY_POLL_S = 0.5


@dataclass(frozen=True)
class ClientConfig:
    """Settings shared by the sync and async shells, resolved once at construction."""

    base_url: str
    api_key: str | None
    timeout: httpx.Timeout
    retry: RetryPolicy
    headers: Mapping[str, str]

    @classmethod
    def resolve(
        cls,
        base_url: str | None,
        api_key: str | None,
        timeout: float | httpx.Timeout | None,
        retry: RetryPolicy | None,
        headers: Mapping[str, str] | None,
        environ: Mapping[str, str],
    ) -> ClientConfig:
        """Fill unset values from ``environ`` (``SUCTION_GRASP_URL``, ``..._API_KEY``)."""
        url = base_url or environ.get(BASE_URL_ENV) or DEFAULT_BASE_URL
        key = api_key if api_key is not None else environ.get(API_KEY_ENV) or None
        return cls(
            base_url=url.rstrip("/"),
            api_key=key,
            timeout=as_timeout(timeout),
            retry=retry if retry is not None else RetryPolicy(),
            headers=dict(headers or {}),
        )

    def request_headers(self, request_id: str | None = None, *, json_body: bool = False) -> dict:
        """Headers of one request (the caller's request id passed through as X-Request-ID)."""
        headers = build_headers(api_key=self.api_key, request_id=request_id, extra=self.headers)
        if json_body:
            headers["Content-Type"] = JSON_CONTENT_TYPE
        return headers

    def url(self, path: str) -> str:
        return f"{self.base_url}{path}"


def readiness_from_response(response: httpx.Response) -> bool:
    """True for 200, False for 503 (not ready yet); any other answer raises its error."""
    if response.is_success:
        return True
    if response.status_code == httpx.codes.SERVICE_UNAVAILABLE:
        return False
    raise error_from_response(response)
