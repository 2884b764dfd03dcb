"""``Predictor``: depth image in, ranked grasps out. Pure numpy; no web framework.

preprocess (the policy's ``PreprocessParams``) -> policy candidates -> ranking
(exclude, approach cone, min separation, top_k) -> poses (quaternion, pre-grasp).
Per-stage milliseconds go to ``Prediction.timings_ms`` under "backproject",
"preprocess", "normals", "inference", "postprocess" and "total" (the route adds
"decode"); a policy may add its own (the learned one adds "sample").
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping

import numpy as np

from service.errors import InvalidFieldError
from service.geometry.camera import CameraIntrinsics
from service.geometry.preprocess import Cloud, preprocess
from service.geometry.transform import transform_directions, validate_rigid
from service.policies import Policy, RequestAwarePolicy
from service.pose.grasp_pose import DEFAULT_STANDOFF_M, grasp_quaternions, pregrasp_position
from service.pose.ranking import rank_grasps
from service.types import GraspResult, Prediction, PredictParams

logger = logging.getLogger(__name__)

#: Below this fraction of valid pixels an answer says the frame is mostly holes.
FEW_VALID_FRACTION = 0.05
WARN_NO_DEPTH = "no valid depth reading in the image (every pixel is 0, NaN or inf)"
WARN_EMPTY_ROI = "no depth reading inside the mask, workspace and depth range"
WARN_NO_GRASPS = "no graspable surface found"
WARN_ALL_FILTERED = "every candidate was removed by exclude / max_approach_angle_deg"


def _ms(start: float) -> float:
    return (time.perf_counter() - start) * 1e3


class Predictor:
    """Answers predict requests with the registered policies.

    Args:
        policies: ``{name: policy}`` (see ``service.policies``).
        default_policy: the name used when a request names none.
        standoff_m: distance of the pre-grasp point back along the approach.
    """

    def __init__(
        self,
        policies: Mapping[str, Policy],
        default_policy: str,
        *,
        standoff_m: float = DEFAULT_STANDOFF_M,
    ) -> None:
        if default_policy not in policies:
            raise ValueError(f"default policy {default_policy!r} is not among {sorted(policies)}")
        self.policies = dict(policies)
        self.default_policy = default_policy
        self.standoff_m = standoff_m

    def predict(
        self,
        depth_m: np.ndarray,
        intrinsics: CameraIntrinsics,
        T_base_cam: np.ndarray,
        params: PredictParams,
    ) -> Prediction:
        """Ranked grasps for one depth frame.

        Args:
            depth_m: (H, W) float depth, metres; 0/NaN/inf = no reading.
            intrinsics: the camera's intrinsics (size must match the image).
            T_base_cam: (4, 4) rigid camera-to-base; identity = answer in the camera frame.
            params: validated per-request options.

        Bad input raises ``InvalidFieldError``; an image with nothing to grasp is an
        empty ``Prediction`` with a warning.
        """
        start_total = time.perf_counter()
        name = params.policy or self.default_policy
        policy = self.policies.get(name)
        if policy is None:
            raise InvalidFieldError(
                f"policy {name!r} is not available (available: {sorted(self.policies)})",
                field="policy",
            )
        T = validate_rigid(T_base_cam)
        timings: dict[str, float] = {}
        workspace = None
        if params.workspace_min_base_m is not None and params.workspace_max_base_m is not None:
            workspace = (params.workspace_min_base_m, params.workspace_max_base_m)
        cloud = preprocess(
            depth_m, intrinsics, T, policy.preprocess_params,
            mask=params.mask, workspace=workspace, depth_range=params.depth_range_m,
            timings=timings,
        )
        warnings: list[str] = []
        total_pixels = intrinsics.width * intrinsics.height
        if cloud.num_valid_pixels == 0:
            warnings.append(WARN_NO_DEPTH)
        elif len(cloud) == 0:
            warnings.append(WARN_EMPTY_ROI)
        elif cloud.num_valid_pixels < FEW_VALID_FRACTION * total_pixels:
            warnings.append(
                f"few valid depth readings: {cloud.num_valid_pixels} of {total_pixels} pixels"
            )

        grasps: list[GraspResult] = []
        num_points = 0
        if len(cloud) > 0:
            start = time.perf_counter()
            if isinstance(policy, RequestAwarePolicy):
                result = policy.candidates_for_request(cloud, params, timings)
            else:
                result = policy.candidates(cloud, timings)
            timings.setdefault("inference", _ms(start))
            num_points = int(result.num_points)
            warnings.extend(getattr(result, "warnings", ()) or ())
            start = time.perf_counter()
            grasps = self._postprocess(cloud, result, params, warnings)
            timings["postprocess"] = _ms(start)
        timings.setdefault("inference", 0.0)
        timings.setdefault("postprocess", 0.0)
        timings["total"] = _ms(start_total)
        logger.debug("predict: policy %s, %d points, %d grasps", name, num_points, len(grasps))
        return Prediction(
            grasps=grasps,
            frame=cloud.frame,
            policy=name,
            model=policy.identity,
            num_points=num_points,
            timings_ms=timings,
            warnings=warnings,
        )

    def _postprocess(
        self, cloud: Cloud, result: object, params: PredictParams, warnings: list[str]
    ) -> list[GraspResult]:
        indices = np.asarray(result.indices, dtype=np.int64)  # type: ignore[attr-defined]
        scores = np.clip(np.asarray(result.scores, dtype=np.float64), 0.0, 1.0)  # type: ignore[attr-defined]
        if len(indices) == 0:
            warnings.append(WARN_NO_GRASPS)
            return []
        normals_cam = getattr(result, "normals_cam", None)
        if normals_cam is not None:
            normals = transform_directions(cloud.T_base_cam, np.asarray(normals_cam, np.float64))
        else:
            normals = cloud.normals_base[indices].astype(np.float64)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        positions = cloud.points_base_m[indices].astype(np.float64)
        approaches = -normals
        order = rank_grasps(
            positions, approaches, scores,
            top_k=params.top_k,
            min_separation_m=params.min_separation_m,
            exclude=params.exclude,
            max_approach_angle_deg=params.max_approach_angle_deg,
            approach_axis=params.approach_axis_base,
        )
        if len(order) == 0:
            warnings.append(WARN_ALL_FILTERED)
            return []
        quaternions = grasp_quaternions(approaches[order])
        pregrasp = pregrasp_position(positions[order], approaches[order], self.standoff_m)
        return [
            GraspResult(
                rank=rank,
                score=float(scores[i]),
                position_m=positions[i],
                approach=approaches[i],
                normal=normals[i],
                quaternion_xyzw=quaternions[rank],
                pixel_uv=cloud.pixels_uv[indices[i]].astype(np.float64),
                pregrasp_position_m=pregrasp[rank],
            )
            for rank, i in enumerate(order.tolist())
        ]
