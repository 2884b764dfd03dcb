"""Domain types passed between the HTTP layer and the predictor.

Plain dataclasses of numpy arrays and floats: no FastAPI, no pydantic. The route turns
a validated ``PredictRequest`` into these, and a ``Prediction`` back into a response.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Default suction cup radius, metres (METHOD.md §7).
DEFAULT_CUP_RADIUS_M = 0.01


@dataclass(frozen=True)
class ExcludeSphere:
    """No grasp may be returned within ``radius_m`` of ``center_base_m`` (base frame)."""

    center_base_m: np.ndarray  # (3,) float64
    radius_m: float


@dataclass(frozen=True)
class PredictParams:
    """Per-request options, already validated, in SI units and the base frame."""

    top_k: int = 10
    policy: str | None = None  # "learned" | "analytic" | None (server default)
    model: str | None = None  # name of a loaded model for the learned policy
    mask: np.ndarray | None = None  # (H, W) bool, True = may be grasped
    workspace_min_base_m: np.ndarray | None = None  # (3,)
    workspace_max_base_m: np.ndarray | None = None  # (3,)
    depth_range_m: tuple[float, float] | None = None
    min_separation_m: float | None = None
    exclude: tuple[ExcludeSphere, ...] = ()
    max_approach_angle_deg: float | None = None
    approach_axis_base: np.ndarray | None = None  # (3,) unit; default [0, 0, -1]
    cup_radius_m: float | None = None


@dataclass(frozen=True)
class GraspResult:
    """One ranked grasp; vectors are in the response frame (base, or camera)."""

    rank: int
    score: float
    position_m: np.ndarray  # (3,)
    approach: np.ndarray  # (3,) unit
    normal: np.ndarray  # (3,) unit, outward
    quaternion_xyzw: np.ndarray  # (4,) unit
    pixel_uv: np.ndarray  # (2,)
    pregrasp_position_m: np.ndarray  # (3,)
    #: Scene-model instance the grasp is on (-1: none); the verified seal and wrench on
    #: the observed surface; the policy's own score before verification.
    instance: int = -1
    seal: float = float("nan")
    wrench: float = float("nan")
    prior: float = float("nan")


@dataclass(frozen=True)
class ModelIdentity:
    name: str
    version: str
    sha256: str


@dataclass
class Prediction:
    grasps: list[GraspResult]
    frame: str  # "base" | "camera"
    policy: str  # "learned" | "analytic"
    model: ModelIdentity
    num_points: int
    timings_ms: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    #: The frame's scene model (``service.scene.Scene``), when one was built.
    scene: Any = None


@dataclass
class Scoring:
    """The answer of ``Predictor.score``: ``points`` (``service.scoring.points.PointScores``,
    camera frame), ``learned`` (M,) the single-point scorer's probabilities (None without
    one; NaN where a query is not valid), and the frame's cloud and scene."""

    points: Any
    learned: np.ndarray | None
    frame: str
    policy: str
    model: ModelIdentity
    scorer: ModelIdentity | None
    T_base_cam: np.ndarray
    timings_ms: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    scene: Any = None
    cloud: Any = None
