"""The analytic policy: farthest-point candidates on the scene model's objects, scored
by the suction model on the observed surface (METHOD.md §7, ``service.scoring.suction``).

For one cloud and its scene (``service.scene``: support, up, region of interest,
instances with estimated centres of mass):

1. Candidates: ``num_candidates`` points of the object instances by farthest point
   sampling, so they spread over every object (the whole ROI when the scene found no
   instance; the support, walls and background are never candidates while it has).
2. Approach = -normal, the normal being a plane fit to the full-resolution readings
   within the cup radius of the contact: the surface the cup lip actually meets.
3. Scores (``service.scoring.verify.score_observed``): seal on the full-resolution
   depth, wrench about the centre of mass of the contact's instance with gravity =
   -up, collision of the cup body with the observed scene; quality = seal * wrench *
   (1 - collision). Candidates below ``min_quality`` (0 by default: none) are dropped.

The predictor then verifies and refines the best of them (``service.scoring.verify``),
as it does for every policy.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from service.geometry.preprocess import Cloud, PreprocessParams
from service.geometry.sampling import farthest_point_sampling
from service.scene import Scene, build_scene, complete_scene
from service.scene.model import WARN_UP_FROM_CAMERA, WARN_UP_FROM_PLANE
from service.scoring.suction import DepthSurface, SuctionModelParams
from service.scoring.verify import (
    GatheredSurface,
    footprint_normals,
    score_observed,
    seal_query_radius,
)
from service.types import DEFAULT_CUP_RADIUS_M, ModelIdentity, PredictParams

from . import PolicyCandidates

__all__ = [
    "ANALYTIC_PREPROCESS",
    "AnalyticParams",
    "AnalyticPolicy",
    "GatheredSurface",
    "WARN_NO_CANDIDATES",
    "WARN_UP_FROM_CAMERA",
    "WARN_UP_FROM_PLANE",
    "footprint_normals",
    "seal_query_radius",
]

logger = logging.getLogger(__name__)

POLICY_NAME = "analytic"
POLICY_VERSION = "2.1.0"

WARN_NO_CANDIDATES = "no surface off the support plane to grasp"


#: The analytic policy's own preprocessing: coarser than a network's input (the seal is
#: judged on the full-resolution depth, the cloud only places candidates), which keeps
#: it within its latency budget.
ANALYTIC_PREPROCESS = PreprocessParams(
    pixel_stride=2,
    voxel_size_m=0.008,
    # Flying pixels sit at depth discontinuities, which the scene model's segmentation
    # already separates; a neighbour-statistics pass would cost a third of the budget.
    outlier_method="none",
    normal_method="view",
)


@dataclass(frozen=True)
class AnalyticParams:
    """Knobs of the analytic policy; metres."""

    num_candidates: int = 256
    cup_radius_m: float = DEFAULT_CUP_RADIUS_M
    #: Quality below this is not returned. Zero-quality candidates stay by default:
    #: verification may move them to a point that seals (an edge 5 mm away, say).
    min_quality: float = 0.0
    suction: SuctionModelParams = field(default_factory=SuctionModelParams)


def _identity(params: AnalyticParams, preprocess: PreprocessParams) -> ModelIdentity:
    """The analytic policy's identity: its version and a hash of every parameter, so an
    answer names exactly the model that gave it."""
    blob = json.dumps(
        {"version": POLICY_VERSION, "policy": asdict(params), "preprocess": preprocess.to_dict()},
        sort_keys=True,
    ).encode()
    return ModelIdentity(POLICY_NAME, POLICY_VERSION, hashlib.sha256(blob).hexdigest())


class AnalyticPolicy:
    """Geometric suction policy (see the module docstring). Stateless, thread-safe."""

    name = POLICY_NAME

    def __init__(
        self,
        params: AnalyticParams | None = None,
        preprocess_params: PreprocessParams = ANALYTIC_PREPROCESS,
    ) -> None:
        self.params = params or AnalyticParams()
        self.preprocess_params = preprocess_params
        self.cup_radius_m = self.params.cup_radius_m
        self.identity = _identity(self.params, preprocess_params)

    def candidates(
        self, cloud: Cloud, timings: dict[str, float] | None = None, *,
        scene: Scene | None = None,
    ) -> PolicyCandidates:
        """Scored candidates with the policy's default cup radius. ``scene`` is the
        frame's scene model (built here from ``cloud`` when not given)."""
        return self._candidates(cloud, scene, self.params.cup_radius_m, timings)

    def candidates_for_request(
        self, cloud: Cloud, params: PredictParams, timings: dict[str, float] | None = None,
        *, scene: Scene | None = None,
    ) -> PolicyCandidates:
        """Scored candidates with the request's cup radius, when it gives one."""
        radius = params.cup_radius_m
        return self._candidates(
            cloud, scene, radius if radius is not None else self.params.cup_radius_m, timings
        )

    def _candidates(
        self, cloud: Cloud, scene: Scene | None, cup_radius_m: float,
        timings: dict[str, float] | None,
    ) -> PolicyCandidates:
        timings = timings if timings is not None else {}
        p = self.params
        empty = PolicyCandidates(np.zeros(0, np.int64), np.zeros(0, np.float32), len(cloud))
        if len(cloud) == 0:
            return empty
        if cloud.depth_m is None or cloud.intrinsics is None:
            raise ValueError("the analytic policy needs the cloud's depth image and intrinsics")
        # The scene's per-instance part (centres of mass, surfaces) is needed at once.
        scene = complete_scene(scene if scene is not None else build_scene(cloud), timings)
        start = time.perf_counter()
        pool = scene.candidate_rows()
        if len(pool) == 0:
            timings["inference"] = (time.perf_counter() - start) * 1e3
            return PolicyCandidates(empty.indices, empty.scores, len(cloud),
                                    warnings=(WARN_NO_CANDIDATES,))
        n = min(p.num_candidates, len(pool))
        picks = pool[farthest_point_sampling(cloud.points_cam_m[pool], n)]
        contacts = cloud.points_cam_m[picks].astype(np.float64)
        surface = scene.surface or DepthSurface(cloud.depth_m, cloud.intrinsics,
                                                cloud.valid_mask)
        normals, scores = score_observed(
            surface, scene.obstacles, scene, contacts,
            scene.instance_labels[picks], cup_radius_m, p.suction, collision="positive",
        )
        good = scores.quality >= p.min_quality
        timings["inference"] = (time.perf_counter() - start) * 1e3
        logger.debug(
            "analytic: %d candidates, %d with quality >= %g", n, int(good.sum()), p.min_quality
        )
        return PolicyCandidates(
            indices=picks[good].astype(np.int64),
            scores=np.clip(scores.quality[good], 0.0, 1.0).astype(np.float32),
            num_points=len(cloud),
            normals_cam=normals[good].astype(np.float32),
        )
