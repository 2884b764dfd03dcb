"""The analytic policy: farthest-point candidates scored by the suction model on the
observed surface (METHOD.md §7, ``service.scoring.suction``).

For one cloud:

1. "Up". With ``camera_to_base`` known, up is the base +z. Without it (identity: the
   answer is in the camera frame) up is the normal of the dominant plane (RANSAC,
   oriented toward the camera), else the camera's -y; both say so in a warning.
2. Support. The dominant plane of the whole frame (a strided sample of every reading,
   not only the ROI), when roughly horizontal (within ``support_max_tilt_deg`` of up)
   and with almost nothing below it, is the table or bin floor the objects stand on:
   its points, and anything below it, are not candidates (a suction cup seals a table
   perfectly, which is not a pick). If that leaves nothing, the plane is itself the
   object (a large box top filling the ROI) and stays graspable.
3. Candidates: ``num_candidates`` points of the rest by farthest point sampling, so
   they spread over every object.
4. Approach = -normal, the normal being a plane fit to the full-resolution readings
   within the cup radius of the contact: the surface the cup lip actually meets.
5. Centre of mass (for the wrench): the cloud is cut into smooth-surface segments
   (points closer than ``segment_link_voxels`` voxels whose depth-image normals differ
   by less than ``segment_max_normal_angle_deg``; depth discontinuities and creases
   separate objects from each other and from what they lean on). The centre of mass
   of a contact is taken over its own segment's points within ``com_radius_m``:
   across gravity, the middle of their extent (a box seen obliquely shows a side
   face, and a plain centroid would lean toward it); along gravity, their mean
   height. Cheap (one KD-tree pair query, one ball query per candidate), robust to
   holes, and it puts the lever arm where the wrench term should punish it: at
   contacts far from the middle of a face. The radius cap keeps a large smooth
   surface from having one far-away centre that would fail every contact on it.
6. Scores: seal on the full-resolution depth (``DepthSurface``), wrench with gravity
   = -up, collision of the cup body with the (voxelised) cloud; quality = seal *
   wrench * (1 - collision). Candidates with zero quality are dropped.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from service.geometry.camera import backproject
from service.geometry.normals import depth_image_normals
from service.geometry.plane import Plane, camera_facing_plane, is_support
from service.geometry.preprocess import Cloud, PreprocessParams
from service.geometry.sampling import farthest_point_sampling
from service.scoring.suction import (
    DepthSurface,
    SuctionModelParams,
    Surface,
    SurfaceIndex,
    score_suction,
)
from service.types import DEFAULT_CUP_RADIUS_M, ModelIdentity, PredictParams

from . import PolicyCandidates

logger = logging.getLogger(__name__)

POLICY_NAME = "analytic"
POLICY_VERSION = "1.0.0"
#: Floor of the segment link length when the cloud is not voxelised, metres.
MIN_LINK_VOXEL_M = 0.005
#: Fixed seed of the support-plane RANSAC: the same frame always gives the same answer.
RANSAC_SEED = 0

WARN_UP_FROM_PLANE = (
    "camera_to_base not given: answering in the camera frame, with gravity taken "
    "against the normal of the dominant support plane"
)
WARN_UP_FROM_CAMERA = (
    "camera_to_base not given and no dominant support plane found: answering in the "
    "camera frame, with gravity assumed along the camera's +y (image down)"
)
WARN_NO_CANDIDATES = "no surface off the support plane to grasp"


#: The analytic policy's own preprocessing: coarser than a network's input (the seal is
#: judged on the full-resolution depth, the cloud only places candidates and centres
#: of mass and checks collisions), which keeps it within its latency budget.
ANALYTIC_PREPROCESS = PreprocessParams(
    pixel_stride=2,
    voxel_size_m=0.008,
    # Flying pixels sit at depth discontinuities, where the depth-image normals are
    # invalid, and those points are never candidates; a neighbour-statistics pass
    # would cost a third of the budget for nothing more.
    outlier_method="none",
    normal_method="view",
)


@dataclass(frozen=True)
class AnalyticParams:
    """Knobs of the analytic policy; metres and degrees."""

    num_candidates: int = 256
    cup_radius_m: float = DEFAULT_CUP_RADIUS_M
    com_radius_m: float = 0.08
    #: Cloud points closer than this many voxels, with normals within the angle, are
    #: linked into one smooth-surface segment.
    segment_link_voxels: float = 1.8
    segment_max_normal_angle_deg: float = 25.0
    #: Pixel step of the depth-image normals used for segmentation, and the depth jump
    #: (metres) between neighbours that marks a discontinuity.
    normal_step_px: int = 3
    discontinuity_m: float = 0.01
    support_distance_m: float = 0.006
    support_max_tilt_deg: float = 30.0
    support_min_fraction: float = 0.1
    ransac_iterations: int = 200
    #: Every k-th pixel of the frame is used to find the support plane.
    support_pixel_stride: int = 4
    #: A plane with more than this fraction of the frame below it is not a support.
    support_max_below_fraction: float = 0.05
    #: Quality at or below this is not returned.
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


class GatheredSurface:
    """One gather of a surface's neighbourhoods around fixed centres at the largest
    radius any later query will use; later queries (same centres, smaller radii) are
    filters of it. The footprint normals and the seal share one image gather."""

    def __init__(self, surface: Surface, centres_m: np.ndarray, radius_m: float) -> None:
        self.surface = surface
        self.centres_m = np.asarray(centres_m, dtype=np.float64)
        self.radius_m = radius_m
        self.owner, self.points = surface.neighbourhoods(self.centres_m, radius_m)
        d = np.asarray(self.points, dtype=np.float64) - self.centres_m[self.owner]
        self._dist_sq = np.einsum("ij,ij->i", d, d)

    def neighbourhoods(
        self, centres_m: np.ndarray, radius_m: float
    ) -> tuple[np.ndarray, np.ndarray]:
        if radius_m > self.radius_m + 1e-12 or not np.array_equal(centres_m, self.centres_m):
            return self.surface.neighbourhoods(centres_m, radius_m)
        keep = self._dist_sq <= radius_m * radius_m
        return self.owner[keep], self.points[keep]

    def sample_spacing_m(self, centres_m: np.ndarray, radius_m: float) -> np.ndarray | None:
        return self.surface.sample_spacing_m(centres_m, radius_m)


def seal_query_radius(
    surface: Surface, contacts_m: np.ndarray, cup_radius_m: float, params: SuctionModelParams
) -> float:
    """The largest radius ``seal_scores`` will query ``surface`` with at these contacts."""
    window = params.seal_height_window * cup_radius_m
    spacing = surface.sample_spacing_m(contacts_m, math.hypot(cup_radius_m + params.ring_band_m,
                                                              window))
    band = params.ring_band_m
    if spacing is not None and len(spacing):
        band = max(band, params.spacing_band_factor * float(np.max(spacing)))
    return math.hypot(cup_radius_m + band, window)


def footprint_normals(
    surface: Surface, contacts_cam_m: np.ndarray, radius_m: float
) -> np.ndarray:
    """Unit normals (M, 3) of the plane fitted to the readings within ``radius_m`` of each
    contact (camera frame), oriented toward the camera."""
    contacts = np.asarray(contacts_cam_m, dtype=np.float64).reshape(-1, 3)
    num = len(contacts)
    owner, points = surface.neighbourhoods(contacts, radius_m)
    d = np.asarray(points, dtype=np.float64) - contacts[owner]
    counts = np.bincount(owner, minlength=num).astype(np.float64)
    safe = np.maximum(counts, 1.0)
    sums = np.stack([np.bincount(owner, d[:, i], minlength=num) for i in range(3)], 1)
    mean = sums / safe[:, None]
    cov = np.empty((num, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            second = np.bincount(owner, d[:, i] * d[:, j], minlength=num) / safe
            cov[:, i, j] = cov[:, j, i] = second - mean[:, i] * mean[:, j]
    _, vecs = np.linalg.eigh(cov)
    normals = vecs[:, :, 0]
    few = counts < 3
    normals[few] = -contacts[few] / np.linalg.norm(contacts[few], axis=1, keepdims=True)
    flip = np.einsum("ij,ij->i", normals, contacts) > 0  # must face the camera at the origin
    normals[flip] *= -1
    return normals


def segment_labels(
    points_m: np.ndarray,
    normals: np.ndarray,
    eligible: np.ndarray,
    link_m: float,
    max_normal_angle_deg: float,
) -> np.ndarray:
    """(N,) int64 smooth-surface segment of each eligible point, -1 for the others.

    Two points are linked when closer than ``link_m`` and their normals differ by less
    than ``max_normal_angle_deg``; segments are the connected components. Creases and
    depth discontinuities (where the normals are invalid, so the points not eligible)
    separate objects from each other and from the walls they lean on.
    """
    labels = np.full(len(points_m), -1, dtype=np.int64)
    rows = np.flatnonzero(eligible)
    if len(rows) == 0:
        return labels
    pairs = cKDTree(points_m[rows]).query_pairs(link_m, output_type="ndarray")
    n = normals[rows]
    cos = np.einsum("ij,ij->i", n[pairs[:, 0]], n[pairs[:, 1]])
    pairs = pairs[cos >= math.cos(math.radians(max_normal_angle_deg))]
    graph = coo_matrix(
        (np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])),
        shape=(len(rows), len(rows)),
    )
    _, labels[rows] = connected_components(graph, directed=False)
    return labels


def centres_of_mass(
    index: SurfaceIndex,
    labels: np.ndarray,
    contact_rows: np.ndarray,
    radius_m: float,
    up: np.ndarray,
) -> np.ndarray:
    """(M, 3) centre of mass of the object under each contact (cloud rows
    ``contact_rows``): the points of the contact's segment within ``radius_m``, taken
    at the middle of their extent across gravity (so a box seen from one side is not
    pulled toward its visible side face) and at their mean height along ``up``."""
    contacts = index.points_m[contact_rows]
    num = len(contacts)
    owner, rows = index.neighbour_rows(contacts, radius_m)
    same = labels[rows] == labels[contact_rows][owner]
    owner, points = owner[same], index.points_m[rows[same]]
    up = up / np.linalg.norm(up)
    e1 = np.cross(up, [1.0, 0.0, 0.0])
    if np.linalg.norm(e1) < 1e-6:
        e1 = np.cross(up, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    basis = np.stack([e1, e2, up])  # rows: two horizontal axes, then up
    local = np.einsum("ij,kj->ik", points, basis)
    com_local = np.einsum("ij,kj->ik", contacts, basis)
    counts = np.bincount(owner, minlength=num)
    has = counts > 0
    starts = np.r_[0, np.cumsum(counts)[:-1]][has]
    if len(starts):
        lo = np.minimum.reduceat(local[:, :2], starts, axis=0)
        hi = np.maximum.reduceat(local[:, :2], starts, axis=0)
        com_local[has, :2] = (lo + hi) / 2
        com_local[has, 2] = np.add.reduceat(local[:, 2], starts) / counts[has]
    return np.einsum("ij,jk->ik", com_local, basis)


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
        self.identity = _identity(self.params, preprocess_params)

    def candidates(
        self, cloud: Cloud, timings: dict[str, float] | None = None
    ) -> PolicyCandidates:
        """Scored candidates with the policy's default cup radius."""
        return self._candidates(cloud, self.params.cup_radius_m, timings)

    def candidates_for_request(
        self, cloud: Cloud, params: PredictParams, timings: dict[str, float] | None = None
    ) -> PolicyCandidates:
        """Scored candidates with the request's cup radius, when it gives one."""
        radius = params.cup_radius_m
        return self._candidates(
            cloud, radius if radius is not None else self.params.cup_radius_m, timings
        )

    def _scene_points(self, cloud: Cloud) -> np.ndarray:
        """A strided sample of every valid reading of the frame (camera frame): the
        support plane is looked for in the whole view, not in the ROI / workspace."""
        if cloud.valid_mask is None or cloud.intrinsics is None or cloud.depth_m is None:
            raise ValueError("the analytic policy needs the cloud's depth image and intrinsics")
        k = self.params.support_pixel_stride
        sample = np.zeros_like(cloud.valid_mask)
        sample[::k, ::k] = cloud.valid_mask[::k, ::k]
        points, _ = backproject(cloud.depth_m, cloud.intrinsics, mask=sample)
        return points

    def _support(
        self, cloud: Cloud, rng: np.random.Generator
    ) -> tuple[np.ndarray, list[str], Plane | None]:
        """(up (3,) camera frame, warnings, support plane or None)."""
        p = self.params
        scene = self._scene_points(cloud)
        plane = camera_facing_plane(
            scene, p.support_distance_m, rng,
            iterations=p.ransac_iterations, min_inlier_fraction=p.support_min_fraction,
        )
        warnings: list[str] = []
        if cloud.frame == "base":
            up = cloud.T_base_cam[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        elif plane is not None:
            up = plane.normal.copy()
            warnings.append(WARN_UP_FROM_PLANE)
        else:
            up = np.array([0.0, -1.0, 0.0])
            warnings.append(WARN_UP_FROM_CAMERA)
        if plane is None or not is_support(plane, scene, up, p.support_distance_m,
                                           max_tilt_deg=p.support_max_tilt_deg,
                                           max_below_fraction=p.support_max_below_fraction):
            return up, warnings, None
        return up, warnings, plane

    def _candidates(
        self, cloud: Cloud, cup_radius_m: float, timings: dict[str, float] | None
    ) -> PolicyCandidates:
        timings = timings if timings is not None else {}
        start = time.perf_counter()
        p = self.params
        empty = PolicyCandidates(np.zeros(0, np.int64), np.zeros(0, np.float32), len(cloud))
        if len(cloud) == 0:
            return empty
        if cloud.depth_m is None or cloud.intrinsics is None:
            raise ValueError("the analytic policy needs the cloud's depth image and intrinsics")
        rng = np.random.default_rng(RANSAC_SEED)
        up, warnings, plane = self._support(cloud, rng)

        eligible = np.ones(len(cloud), dtype=bool)
        if plane is not None:
            height = plane.signed_distance(cloud.points_cam_m) * np.sign(plane.normal @ up)
            eligible = height > p.support_distance_m
            if not eligible.any():
                # Everything in the ROI lies on the support: it is the object itself
                # (a large flat box top filling the view, say).
                eligible = np.ones(len(cloud), dtype=bool)
        pool = np.flatnonzero(eligible)
        if len(pool) == 0:
            timings["inference"] = (time.perf_counter() - start) * 1e3
            return PolicyCandidates(empty.indices, empty.scores, len(cloud),
                                    warnings=(*warnings, WARN_NO_CANDIDATES))

        surface = DepthSurface(cloud.depth_m, cloud.intrinsics, cloud.valid_mask)
        obstacles = SurfaceIndex(cloud.points_cam_m)
        voxel = max(self.preprocess_params.voxel_size_m, MIN_LINK_VOXEL_M)
        point_normals, normal_ok = depth_image_normals(
            surface.depth_m, surface.rays, cloud.pixels_uv,
            p.normal_step_px, p.discontinuity_m,
        )
        labels = segment_labels(
            obstacles.points_m, point_normals, eligible & normal_ok,
            p.segment_link_voxels * voxel, p.segment_max_normal_angle_deg,
        )
        eligible &= labels >= 0
        pool = np.flatnonzero(eligible)
        if len(pool) == 0:
            timings["inference"] = (time.perf_counter() - start) * 1e3
            return PolicyCandidates(empty.indices, empty.scores, len(cloud),
                                    warnings=(*warnings, WARN_NO_CANDIDATES))

        n = min(p.num_candidates, len(pool))
        picks = pool[farthest_point_sampling(cloud.points_cam_m[pool], n)]
        contacts = cloud.points_cam_m[picks].astype(np.float64)
        gathered = GatheredSurface(
            surface, contacts, seal_query_radius(surface, contacts, cup_radius_m, p.suction)
        )
        normals = footprint_normals(gathered, contacts, cup_radius_m)
        com = centres_of_mass(obstacles, labels, picks, p.com_radius_m, up)
        scores = score_suction(
            gathered, contacts, -normals, com, -up, cup_radius_m,
            obstacles=obstacles, params=p.suction, chunk=max(1, n),
        )
        good = scores.quality > p.min_quality
        timings["inference"] = (time.perf_counter() - start) * 1e3
        logger.debug(
            "analytic: %d candidates, %d with quality > %g", n, int(good.sum()), p.min_quality
        )
        return PolicyCandidates(
            indices=picks[good].astype(np.int64),
            scores=np.clip(scores.quality[good], 0.0, 1.0).astype(np.float32),
            num_points=len(cloud),
            normals_cam=normals[good].astype(np.float32),
            warnings=tuple(warnings),
        )
