"""Wire schemas of the grasp service (v1), shared by the service and the client SDK.

This module depends on pydantic and the standard library only, so that ``clients``
can import it without pulling in the service's heavy dependencies. Requests forbid
unknown fields (a typo in a field name is a 422, not a silently ignored option);
responses ignore unknown fields so that older clients survive newer servers.

Field names marked *fixed* in the API contract must not be renamed.
"""

from __future__ import annotations

import math
from datetime import UTC, datetime
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from pydantic.json_schema import SkipJsonSchema

#: Most grasps one request may ask for.
MAX_TOP_K = 100
#: Default number of ranked grasps.
DEFAULT_TOP_K = 10
#: Default metres per unit of a uint16 depth image (millimetres).
DEFAULT_DEPTH_SCALE = 0.001

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Matrix4 = Annotated[list[Annotated[list[float], Field(min_length=4, max_length=4)]],
                    Field(min_length=4, max_length=4)]

IDENTITY_4X4: list[list[float]] = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
]


#: Largest coordinate, metres, accepted anywhere in a request. A robot cell is far
#: smaller; the bound keeps squared distances and products finite in float64.
MAX_COORDINATE_M = 1.0e4


def _require_finite(values: list[float], name: str) -> None:
    for value in values:
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value!r}")


def _require_coordinates(values: list[float], name: str) -> None:
    _require_finite(values, name)
    for value in values:
        if abs(value) > MAX_COORDINATE_M:
            raise ValueError(f"{name} must be within ±{MAX_COORDINATE_M:g} m, got {value!r}")


#: Longest request id the service records (and echoes from ``X-Request-ID``).
MAX_REQUEST_ID_LENGTH = 128
#: Longest robot or cell name of a feedback report.
MAX_ROBOT_NAME_LENGTH = 200

Outcome = Literal["success", "failure"]
FailureReason = Literal["no_seal", "dropped", "collision", "unreachable", "other"]


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Response(BaseModel):
    model_config = ConfigDict(extra="ignore", protected_namespaces=())


# --------------------------------------------------------------------------- requests


class DepthImage(_Request):
    """An encoded depth image."""

    encoding: Literal["png", "npy", "raw"] = Field(
        description="'png': 16-bit grayscale PNG; 'npy': NumPy .npy of uint16 or float32, 2-D; "
        "'raw': little-endian bytes, needs dtype, width and height"
    )
    data: str = Field(description="The encoded bytes, base64 (standard alphabet).")
    scale: float = Field(
        default=DEFAULT_DEPTH_SCALE,
        gt=0.0,
        le=1.0,
        description="Metres per unit for uint16 depth (0.001 = millimetres). "
        "float32 depth is metres.",
    )
    dtype: Literal["uint16", "float32"] | None = Field(
        default=None, description="Element type of 'raw' data (little-endian)."
    )
    width: int | None = Field(default=None, gt=0, description="Columns of 'raw' data.")
    height: int | None = Field(default=None, gt=0, description="Rows of 'raw' data.")

    @model_validator(mode="after")
    def _raw_needs_layout(self) -> DepthImage:
        if self.encoding == "raw":
            missing = [n for n in ("dtype", "width", "height") if getattr(self, n) is None]
            if missing:
                raise ValueError(f"encoding 'raw' needs {', '.join(missing)}")
        return self


class Intrinsics(_Request):
    """Pinhole intrinsics K = [[fx, skew, cx], [0, fy, cy], [0, 0, 1]] in pixels."""

    fx: float = Field(gt=0.0, description="Focal length along x, pixels.")
    fy: float = Field(gt=0.0, description="Focal length along y, pixels.")
    cx: float = Field(description="Principal point column, pixels.")
    cy: float = Field(description="Principal point row, pixels.")
    width: int = Field(gt=0, le=16384, description="Image width, pixels; must match the image.")
    height: int = Field(gt=0, le=16384, description="Image height, pixels; must match the image.")
    skew: float = Field(default=0.0, description="Axis skew s of K.")

    @field_validator("fx", "fy", "cx", "cy", "skew")
    @classmethod
    def _finite(cls, value: float) -> float:
        if not math.isfinite(value):
            raise ValueError("must be finite")
        return value


class Workspace(_Request):
    """Axis-aligned box in the base frame, metres; points outside are ignored."""

    min: Vec3
    max: Vec3

    @model_validator(mode="after")
    def _ordered(self) -> Workspace:
        _require_coordinates(self.min, "workspace.min")
        _require_coordinates(self.max, "workspace.max")
        if any(lo >= hi for lo, hi in zip(self.min, self.max, strict=True)):
            raise ValueError("workspace.min must be below workspace.max on every axis")
        return self


class ExcludeRegion(_Request):
    """A sphere (base frame, metres) in which no grasp may be returned."""

    position: Vec3
    radius: float = Field(gt=0.0, le=10.0)

    @field_validator("position")
    @classmethod
    def _finite(cls, value: list[float]) -> list[float]:
        _require_coordinates(value, "position")
        return value


class PredictOptions(_Request):
    """Every field of a predict request except the depth image itself.

    This is also the JSON of the ``request`` part of a multipart request.
    """

    intrinsics: Intrinsics
    camera_to_base: Matrix4 = Field(
        default_factory=lambda: [row[:] for row in IDENTITY_4X4],
        description="4x4 rigid transform, p_base = T @ p_camera. "
        "Identity: answer in the camera frame.",
    )
    top_k: int = Field(default=DEFAULT_TOP_K, ge=1, le=MAX_TOP_K)
    policy: Literal["learned", "analytic"] | None = Field(
        default=None,
        description="Absent: the server's default ('learned' whenever a model is loaded).",
    )
    model: str | None = Field(
        default=None, description="Name of a loaded model to use for the learned policy."
    )
    mask: str | None = Field(
        default=None,
        description="ROI image (PNG or NPY, base64), same size as the depth; "
        "nonzero = may be grasped.",
    )
    workspace: Workspace | None = None
    depth_range: Annotated[list[float], Field(min_length=2, max_length=2)] | None = Field(
        default=None, description="[near, far] metres along the optical axis."
    )
    min_separation: float | None = Field(
        default=None, ge=0.0, le=10.0,
        description="Metres between any two returned grasps (absent: the cup's radius, "
        "so that no fallback seals on the same spot as an earlier grasp; 0: no thinning)."
    )
    exclude: list[ExcludeRegion] = Field(default_factory=list, max_length=1000)
    max_approach_angle_deg: float | None = Field(default=None, ge=0.0, le=180.0)
    approach_axis: Vec3 | None = Field(
        default=None,
        description="Reference direction in the base frame for max_approach_angle_deg "
        "(default: straight down, [0, 0, -1]).",
    )
    cup_radius: float | None = Field(default=None, gt=0.001, le=0.1, description="Metres.")

    @field_validator("camera_to_base")
    @classmethod
    def _finite_matrix(cls, value: list[list[float]]) -> list[list[float]]:
        for row in value:
            _require_finite(row, "camera_to_base")
        translation = [row[3] for row in value[:3]]
        _require_coordinates(translation, "camera_to_base translation")
        return value

    @field_validator("depth_range")
    @classmethod
    def _range(cls, value: list[float] | None) -> list[float] | None:
        if value is not None:
            _require_finite(value, "depth_range")
            near, far = value
            if not (0.0 <= near < far):
                raise ValueError("depth_range must be [near, far] with 0 <= near < far")
        return value

    @field_validator("approach_axis")
    @classmethod
    def _axis(cls, value: list[float] | None) -> list[float] | None:
        if value is not None:
            _require_finite(value, "approach_axis")
            if math.sqrt(sum(v * v for v in value)) < 1e-9:
                raise ValueError("approach_axis must be a non-zero vector")
        return value


class PredictRequest(PredictOptions):
    """JSON body of ``POST /v1/predict``."""

    depth: DepthImage


#: Most points one score request may ask about.
MAX_SCORE_POINTS = 256


class ScorePoint(_Request):
    """One query of ``POST /v1/score``: a pixel, or a position in the answer's frame."""

    pixel: Annotated[list[float], Field(min_length=2, max_length=2)] | None = Field(
        default=None, description="[u, v] in the input image; the contact is its depth reading."
    )
    position: Vec3 | None = Field(
        default=None,
        description="[x, y, z] metres in the answer's frame (base, or camera when "
        "camera_to_base is identity); the contact is the reading at its pixel.",
    )
    approach: Vec3 | None = Field(
        default=None,
        description="Unit vector the cup travels along, in the answer's frame "
        "(default: minus the surface normal at the contact).",
    )

    @model_validator(mode="after")
    def _one_location(self) -> ScorePoint:
        if (self.pixel is None) == (self.position is None):
            raise ValueError("give exactly one of pixel and position")
        if self.pixel is not None:
            _require_finite(self.pixel, "pixel")
        if self.position is not None:
            _require_coordinates(self.position, "position")
        if self.approach is not None:
            _require_finite(self.approach, "approach")
            if math.sqrt(sum(v * v for v in self.approach)) < 1e-9:
                raise ValueError("approach must be a non-zero vector")
        return self


class ScoreOptions(PredictOptions):
    """Every field of a score request except the depth image (the JSON of the multipart
    ``request`` part): the predict options without ``top_k``, plus ``points``."""

    top_k: SkipJsonSchema[None] = Field(default=None, exclude=True)  # type: ignore[assignment]
    points: list[ScorePoint] = Field(min_length=1, max_length=MAX_SCORE_POINTS)
    include_scene: bool = Field(
        default=False,
        description="Also answer the scene model (support, up, instances, a coarse grid of "
        "the frame) under `scene`; what the viewer draws.",
    )

    @field_validator("top_k", mode="before")
    @classmethod
    def _no_top_k(cls, value: object) -> None:
        if value is not None:
            raise ValueError("is not a field of a score request (it scores the points given)")
        return None


class ScoreRequest(ScoreOptions):
    """JSON body of ``POST /v1/score``."""

    depth: DepthImage


class FeedbackRequest(_Request):
    """JSON body of ``POST /v1/feedback``: what happened when a robot tried one grasp."""

    request_id: str = Field(
        min_length=1, max_length=MAX_REQUEST_ID_LENGTH,
        description="The request_id of an earlier /v1/predict answer.",
    )
    rank: int = Field(ge=0, lt=MAX_TOP_K, description="The rank of the grasp that was tried.")
    outcome: Outcome
    reason: FailureReason | None = Field(default=None, description="Why a pick failed.")
    vacuum: float | None = Field(
        default=None, description="The vacuum reading, in any unit the cell uses."
    )
    robot: str | None = Field(
        default=None, min_length=1, max_length=MAX_ROBOT_NAME_LENGTH,
        description="The robot or cell that tried it.",
    )
    tried_at: datetime | None = Field(
        default=None,
        description="ISO 8601 time of the try; without a zone it is UTC. "
        "Default: when the feedback is received.",
    )

    @field_validator("vacuum")
    @classmethod
    def _finite_vacuum(cls, value: float | None) -> float | None:
        if value is not None and not math.isfinite(value):
            raise ValueError("must be finite")
        return value

    @field_validator("tried_at")
    @classmethod
    def _utc(cls, value: datetime | None) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


# --------------------------------------------------------------------------- responses


class Grasp(_Response):
    rank: int = Field(description="0-based position in the fallback order.")
    score: float = Field(ge=0.0, le=1.0, description="Predicted probability of a sealed pick.")
    position: list[float] = Field(description="Contact point [x, y, z], metres, in `frame`.")
    approach: list[float] = Field(description="Unit vector the cup travels along, in `frame`.")
    normal: list[float] = Field(description="Outward unit surface normal, in `frame`.")
    quaternion: list[float] = Field(description="Tool frame orientation [x, y, z, w].")
    pixel: list[float] = Field(description="[u, v] of the contact in the input image.")
    pregrasp_position: list[float] | None = Field(
        default=None, description="A point back along the approach, clear of the surface."
    )
    instance: int | None = Field(
        default=None,
        description="The object instance (of the service's scene model) the grasp is on; "
        "the fallback order alternates between instances, so a later grasp may score "
        "higher than an earlier one on an object already tried.",
    )


class ModelRef(_Response):
    name: str
    version: str
    sha256: str


class PredictResponse(_Response):
    grasps: list[Grasp]
    frame: Literal["base", "camera"]
    model: ModelRef
    policy: Literal["learned", "analytic"] | None = None
    request_id: str
    timings_ms: dict[str, float]
    num_points: int | None = None
    warnings: list[str] = Field(default_factory=list)


class PointScore(_Response):
    """The answer for one query of ``POST /v1/score``."""

    index: int = Field(description="The query's position in `points`.")
    valid: bool = Field(description="False when the query hits no surface; see `reason`.")
    reason: str | None = Field(default=None, description="Why the query is not valid.")
    score: float | None = Field(
        default=None, ge=0.0, le=1.0,
        description="The learned single-point scorer's probability of a sealed, successful "
        "pick (null when no scorer is loaded, or the query is not valid).",
    )
    seal: float | None = Field(default=None, ge=0.0, le=1.0)
    wrench: float | None = Field(default=None, ge=0.0, le=1.0)
    quality: float | None = Field(default=None, ge=0.0, le=1.0,
                                  description="seal * wrench * (1 - collision).")
    collision: bool | None = Field(default=None, description="The cup body hits the scene.")
    position: list[float] | None = Field(default=None, description="Contact scored, in `frame`.")
    normal: list[float] | None = Field(default=None, description="Footprint normal, in `frame`.")
    approach: list[float] | None = Field(default=None, description="Approach used, in `frame`.")
    pixel: list[float] | None = Field(default=None, description="[u, v] of the contact.")
    instance: int | None = Field(
        default=None, description="Scene-model instance the contact is on (null: none)."
    )


class SceneInstance(_Response):
    id: int
    com: list[float] = Field(description="Estimated centre of mass, in `frame`.")
    extent: list[float] = Field(description="Width and depth on the support, height, metres.")
    cut_by_border: bool
    num_cells: int
    pixel: list[float] = Field(description="[u, v] mean pixel of its grid cells.")


class SceneSupport(_Response):
    normal: list[float] = Field(description="Unit normal (along up), in `frame`.")
    offset: float = Field(description="n . p + offset = 0 for p on the plane, metres.")


class SceneGrid(_Response):
    """The scene model's grid: every ``stride``-th pixel, row-major."""

    stride: int
    width: int
    height: int
    depth_m: list[float] = Field(description="Camera z per cell, metres; 0 = no reading.")
    labels: list[int] = Field(description="Instance per cell; -1 none, -2 the support.")


class SceneSummary(_Response):
    """What the scene model took the frame to be (``include_scene``)."""

    up: list[float]
    up_source: str
    support: SceneSupport | None = None
    instances: list[SceneInstance] = Field(default_factory=list)
    grid: SceneGrid
    points: list[float] = Field(
        default_factory=list,
        description="Grid points with a reading, [x, y, z, ...] flattened, in `frame`.",
    )
    point_labels: list[int] = Field(default_factory=list, description="Label of each point.")


class ScoreResponse(_Response):
    scores: list[PointScore]
    frame: Literal["base", "camera"]
    model: ModelRef
    scorer: ModelRef | None = Field(default=None, description="The single-point scorer.")
    request_id: str
    timings_ms: dict[str, float]
    warnings: list[str] = Field(default_factory=list)
    scene: SceneSummary | None = None


class ErrorDetail(_Response):
    code: str
    message: str
    request_id: str


class ErrorResponse(_Response):
    error: ErrorDetail


class ModelCard(_Response):
    name: str
    version: str
    sha256: str
    policy: Literal["learned", "analytic"]
    num_points: int | None = None
    default: bool = False
    metrics: dict[str, float] = Field(default_factory=dict)
    inputs: list[dict[str, object]] = Field(default_factory=list)
    outputs: list[dict[str, object]] = Field(default_factory=list)


class ModelsResponse(_Response):
    models: list[ModelCard]
    default_policy: Literal["learned", "analytic"]


class HealthResponse(_Response):
    status: str
    detail: str | None = None


# --------------------------------------------------------------------------- feedback


class FeedbackResponse(_Response):
    """Answer of ``POST /v1/feedback`` (201 recorded, 200 an exact repeat)."""

    feedback_id: str
    request_id: str
    rank: int
    outcome: Outcome
    recorded_at: datetime


class FeedbackRecord(_Response):
    """One recorded try, as ``GET /v1/requests/{request_id}`` lists it."""

    feedback_id: str
    rank: int
    outcome: Outcome
    reason: FailureReason | None = None
    vacuum: float | None = None
    robot: str | None = None
    tried_at: datetime
    recorded_at: datetime


class RecordedAnswer(PredictResponse):
    """``GET /v1/requests/{request_id}``: the recorded answer and its feedback."""

    recorded_at: datetime
    request: dict[str, object] = Field(
        default_factory=dict,
        description="What was asked: `intrinsics`, `camera_to_base` and the other options "
        "(`mask` says only whether there was one).",
    )
    feedback: list[FeedbackRecord] = Field(default_factory=list)
    frame_recorded: bool = Field(
        default=False, description="Whether the depth frame is kept in the data directory."
    )


class OutcomeStats(_Response):
    total: int
    successes: int
    success_rate: float | None = Field(description="successes / total; null when total is 0.")


class ModelOutcomeStats(OutcomeStats):
    name: str
    version: str
    policy: str


class PolicyOutcomeStats(OutcomeStats):
    policy: str


class RankOutcomeStats(OutcomeStats):
    rank: int


class FeedbackStats(OutcomeStats):
    """``GET /v1/feedback/stats``: success rates over the reported tries."""

    by_model: list[ModelOutcomeStats] = Field(default_factory=list)
    by_policy: list[PolicyOutcomeStats] = Field(default_factory=list)
    by_rank: list[RankOutcomeStats] = Field(default_factory=list)
