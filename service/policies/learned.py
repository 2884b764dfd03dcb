"""The learned policy: PointNet++ backbone, sampler and classifier run by onnxruntime.

The network sees exactly what it was trained on: the cloud is preprocessed with the
``PreprocessParams`` stored in the model's manifest (not the service's defaults), the
network input is ``num_points`` points of that cloud in farthest-point order, in the
base frame, with their normals. The sampler's picks, deduplicated (a pick repeats when
the cloud had fewer points than the network takes, or when the sampler chose a point
twice), are the candidates; each keeps the classifier's score. The approach of a
candidate is its inverted surface normal, which the grasp-pose stage turns into a
tool frame.
"""

from __future__ import annotations

import logging
import time
import numpy as np

from service.geometry.preprocess import Cloud, PreprocessParams, sample_network_input
from service.inference.manifest import ModelBundle
from service.policies import PolicyCandidates
from service.types import ModelIdentity

logger = logging.getLogger(__name__)

POLICY_NAME = "learned"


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
        timings["sample"] = (time.perf_counter() - start) * 1e3

        start = time.perf_counter()
        output = self.bundle.session.run(points_m, normals)
        timings["inference"] = (time.perf_counter() - start) * 1e3

        picked_rows = input_rows[output.sample_indices]
        rows, scores = unique_best(picked_rows, np.clip(output.sample_scores, 0.0, 1.0))
        return PolicyCandidates(rows, scores, min(len(cloud), self.num_points))
