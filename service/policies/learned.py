"""The learned policy: PointNet++ backbone, sampler and classifier run by onnxruntime.

The network sees exactly what it was trained on: the cloud is preprocessed with the
``PreprocessParams`` stored in the model's manifest (not the service's defaults), the
network input is ``num_points`` points of that cloud in farthest-point order, in the
base frame, with their normals. The sampler's picks, deduplicated (a pick repeats when
the cloud had fewer points than the network takes, or when the sampler chose a point
twice), are the candidates; each keeps the classifier's score. The approach of a
candidate is its inverted surface normal, which the grasp-pose stage turns into a
tool frame.

The network was trained in a base frame whose +z points up. When a request gives no
``camera_to_base`` the cloud is in the camera frame, so the policy finds "up" as the
analytic policy does (the normal of the dominant support plane, oriented toward the
camera; else the camera's -y), rotates the network input so that up is +z, and says so
in a warning. The rotation changes what the network sees, not which points it returns.
"""

from __future__ import annotations

import logging
import time
import numpy as np

from service.geometry.plane import dominant_plane
from service.geometry.preprocess import Cloud, PreprocessParams, sample_network_input
from service.inference.manifest import ModelBundle
from service.policies import PolicyCandidates
from service.policies.analytic import WARN_UP_FROM_CAMERA, WARN_UP_FROM_PLANE
from service.types import ModelIdentity

logger = logging.getLogger(__name__)

POLICY_NAME = "learned"

#: Support-plane search of camera-frame requests (as the analytic policy's defaults).
SUPPORT_DISTANCE_M = 0.006
SUPPORT_MIN_FRACTION = 0.1
SUPPORT_RANSAC_ITERATIONS = 200
#: Fixed RANSAC seed: the same frame always gives the same answer.
SUPPORT_RANSAC_SEED = 0
#: The camera's "up" when no support plane is found: image up, -y of the optical frame.
CAMERA_UP = np.array([0.0, -1.0, 0.0])
_BASE_UP = np.array([0.0, 0.0, 1.0])


def rotation_taking(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) proper rotation R with R @ a = b for unit vectors a, b (Rodrigues)."""
    a = np.asarray(a, dtype=np.float64) / np.linalg.norm(a)
    b = np.asarray(b, dtype=np.float64) / np.linalg.norm(b)
    axis = np.cross(a, b)
    sin, cos = float(np.linalg.norm(axis)), float(a @ b)
    if sin < 1e-9:
        if cos > 0:
            return np.eye(3)
        # Opposite vectors: a half turn about any axis orthogonal to a.
        helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        axis = np.cross(a, helper)
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    axis /= sin
    cross = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]],
                      [-axis[1], axis[0], 0.0]])
    return np.eye(3) + sin * cross + (1.0 - cos) * (cross @ cross)


def camera_up(points_cam_m: np.ndarray) -> tuple[np.ndarray, str]:
    """Up (3,) in the camera frame for a cloud with no extrinsics, and the warning to give.

    The dominant plane's normal oriented toward the camera (a table or bin floor seen
    from above), else the camera's -y.
    """
    rng = np.random.default_rng(SUPPORT_RANSAC_SEED)
    plane = dominant_plane(points_cam_m, SUPPORT_DISTANCE_M, rng,
                           iterations=SUPPORT_RANSAC_ITERATIONS,
                           min_inlier_fraction=SUPPORT_MIN_FRACTION)
    if plane is None:
        return CAMERA_UP.copy(), WARN_UP_FROM_CAMERA
    # The camera sits at the origin: n . 0 + d > 0 puts it on the normal's side.
    normal = plane.normal if plane.offset >= 0 else -plane.normal
    return normal / np.linalg.norm(normal), WARN_UP_FROM_PLANE


def unique_best(indices: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Deduplicate ``indices`` (M,), keeping each one's highest score; sorted best first.

    Ties in score keep the lower index first, so the order is deterministic.
    """
    indices = np.asarray(indices, dtype=np.int64)
    scores = np.asarray(scores, dtype=np.float32)
    if indices.size == 0:
        return indices, scores
    # Sort by index, then by descending score; the first row of each index is its best.
    order = np.lexsort((-scores, indices))
    sorted_idx = indices[order]
    first = np.r_[True, sorted_idx[1:] != sorted_idx[:-1]]
    best_idx, best_scores = sorted_idx[first], scores[order][first]
    ranking = np.lexsort((best_idx, -best_scores))
    return best_idx[ranking], best_scores[ranking]


class LearnedPolicy:
    """Scores a preprocessed cloud with one loaded, verified ONNX model.

    Thread-safe: the only shared state is the onnxruntime session, whose ``run`` may be
    called concurrently. FPS starts at the cloud's first point, so the same frame always
    gives the same answer.
    """

    name = POLICY_NAME

    def __init__(self, bundle: ModelBundle) -> None:
        self.bundle = bundle
        manifest = bundle.manifest
        self.preprocess_params = PreprocessParams.from_dict(manifest.preprocess)
        self.num_points = manifest.num_points
        self.cup_radius_m = manifest.cup_radius_m
        self.positive_threshold = manifest.positive_threshold
        self.identity = ModelIdentity(manifest.name, manifest.version, manifest.sha256)
        if self.preprocess_params.num_points != self.num_points:
            logger.warning(
                "model %s: manifest preprocess.num_points %d differs from the graph's %d; "
                "the graph's count is used",
                manifest.name, self.preprocess_params.num_points, self.num_points,
            )

    def candidates(self, cloud: Cloud, timings: dict[str, float] | None = None) -> PolicyCandidates:
        """Run the network on ``cloud`` (any size) and return its deduplicated picks.

        ``indices`` are unique rows of ``cloud``, best first, with ``scores`` in [0, 1];
        ``num_points`` is how many distinct points reached the network.

        ``timings``, when given, receives "sample" (FPS of the network input) and
        "inference" (onnxruntime) in milliseconds.
        """
        timings = timings if timings is not None else {}
        if len(cloud) == 0:
            empty = np.empty(0, dtype=np.int64)
            return PolicyCandidates(empty, np.empty(0, dtype=np.float32), 0)
        start = time.perf_counter()
        input_rows = sample_network_input(cloud, self.num_points)
        points_m = cloud.points_base_m[input_rows]
        normals = cloud.normals_base[input_rows]
        warnings: tuple[str, ...] = ()
        if cloud.frame == "camera":
            up, warning = camera_up(cloud.points_cam_m)
            R_up_cam = rotation_taking(up, _BASE_UP).astype(np.float32)
            points_m = cloud.points_cam_m[input_rows] @ R_up_cam.T
            normals = cloud.normals_cam[input_rows] @ R_up_cam.T
            warnings = (warning,)
        timings["sample"] = (time.perf_counter() - start) * 1e3

        start = time.perf_counter()
        output = self.bundle.session.run(points_m, normals)
        timings["inference"] = (time.perf_counter() - start) * 1e3

        picked_rows = input_rows[output.sample_indices]
        rows, scores = unique_best(picked_rows, np.clip(output.sample_scores, 0.0, 1.0))
        return PolicyCandidates(rows, scores, min(len(cloud), self.num_points),
                                warnings=warnings)
