"""The serving pipeline, built the way the server builds it, asked as a new user asks.

``serving_predictors`` loads the bundle through ``service.api.registry.PolicyRegistry``
(the server's lifespan does the same: sha256 and I/O verification, warm-up) and takes
each policy's predictor from ``select``; ``ask`` calls ``Predictor.predict`` with no
mask and no workspace, every other option at the API's default.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from service.geometry.camera import CameraIntrinsics, project
from service.types import PredictParams

#: Grasps asked for (the fallback order a robot would walk).
TOP_K = 5


@dataclass(frozen=True)
class Answer:
    """One answer: K grasps, best first, in the base frame (the camera frame when the
    request gave no extrinsics), their scores, pixels and the answer's warnings."""

    positions_m: np.ndarray  # (K, 3) float64
    approaches: np.ndarray  # (K, 3) float64, unit
    scores: np.ndarray  # (K,) float64
    pixels_uv: np.ndarray  # (K, 2) float64, the positions projected into the image
    warnings: tuple[str, ...]
    timings_ms: dict[str, float]


def serving_predictors(model_dir: Path, policies: tuple[str, ...]) -> dict[str, Any]:
    """``{policy: predictor}`` for a model bundle, exactly as the server loads it."""
    from service.api.registry import PolicyRegistry
    from service.settings import Settings

    registry = PolicyRegistry.load(Settings(model_dir=Path(model_dir)))
    if registry.problems:
        raise RuntimeError("; ".join(registry.problems))
    return {name: registry.select(name, None)[1] for name in policies}


def ask(predictor: Any, policy: str, depth_m: np.ndarray, intrinsics: CameraIntrinsics,
        T_base_cam: np.ndarray, top_k: int = TOP_K) -> Answer:
    """``predictor.predict`` as a new user calls it (no mask, no workspace)."""
    prediction = predictor.predict(depth_m, intrinsics, T_base_cam,
                                   PredictParams(top_k=top_k, policy=policy))
    grasps = prediction.grasps
    positions = np.array([g.position_m for g in grasps], np.float64).reshape(-1, 3)
    approaches = np.array([g.approach for g in grasps], np.float64).reshape(-1, 3)
    T = np.asarray(T_base_cam, np.float64)
    if prediction.frame == "camera":
        T = np.eye(4)
    points_cam = (positions - T[:3, 3]) @ T[:3, :3]
    return Answer(
        positions_m=positions,
        approaches=approaches,
        scores=np.array([g.score for g in grasps], np.float64),
        pixels_uv=project(points_cam, intrinsics).reshape(-1, 2),
        warnings=tuple(prediction.warnings),
        timings_ms=dict(prediction.timings_ms),
    )
