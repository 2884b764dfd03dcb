"""Score given points: "how good is a suction at THIS point?" (``POST /v1/score``).

Each query is a pixel or a position in the answer's frame, optionally with an approach.
It is resolved to the contact actually scored, the depth reading of its pixel (a
position is projected to its pixel; a position farther than ``max_off_surface_m`` from
that reading is off the surface), and every valid contact is scored by the one analytic
model the predictor verifies its candidates with (``scoring.verify.score_observed``: the
footprint plane's normal, seal on the observed depth, wrench about the centre of mass of
the scene-model instance it is on, collision of the cup body).

Camera frame, metres, inside; the answer's frame (base, or camera) at the edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.geometry.camera import pixel_rays, project
from service.geometry.preprocess import Cloud
from service.geometry.transform import transform_directions, transform_points
from service.scene import Scene
from service.scoring.suction import DepthSurface, SuctionModelParams
from service.scoring.verify import score_observed

#: A position farther than this from the reading at its pixel is not on the surface.
MAX_OFF_SURFACE_M = 0.01
REASON_OUTSIDE_IMAGE = "outside the image"
REASON_NO_READING = "no depth reading at this pixel (0, NaN or outside the depth range)"
REASON_OUTSIDE_MASK = "outside the mask"
REASON_OUTSIDE_WORKSPACE = "outside the workspace"
REASON_BEHIND_CAMERA = "behind the camera"


def reason_off_surface(distance_m: float) -> str:
    return (f"{distance_m * 100:.1f} cm off the observed surface (more than "
            f"{MAX_OFF_SURFACE_M * 100:.0f} cm from the depth reading at its pixel)")


@dataclass(frozen=True)
class PointQuery:
    """One query: ``pixel_uv`` (2,) or ``position_m`` (3,) in the answer's frame, and
    optionally ``approach`` (3,) unit in the answer's frame."""

    pixel_uv: np.ndarray | None = None
    position_m: np.ndarray | None = None
    approach: np.ndarray | None = None


@dataclass(frozen=True)
class PointScores:
    """Per query (M,): ``valid`` bool, ``reason`` (None when valid); contacts in the
    camera frame: ``contacts_cam_m``, ``normals_cam``, ``approaches_cam`` (M, 3);
    ``pixels_uv`` (M, 2); ``seal``, ``wrench``, ``quality`` (M,) float64; ``collision``
    (M,) bool; ``instance`` (M,) int64 (-1: none). Rows that are not valid hold NaN."""

    valid: np.ndarray
    reason: tuple[str | None, ...]
    contacts_cam_m: np.ndarray
    normals_cam: np.ndarray
    approaches_cam: np.ndarray
    pixels_uv: np.ndarray
    seal: np.ndarray
    wrench: np.ndarray
    quality: np.ndarray
    collision: np.ndarray
    instance: np.ndarray

    def __len__(self) -> int:
        return int(self.valid.shape[0])


def all_invalid(queries: list[PointQuery], reason: str) -> PointScores:
    """Scores of queries none of which can be scored, for ``reason``."""
    num = len(queries)
    nan3 = np.full((num, 3), np.nan)
    nan = np.full(num, np.nan)
    return PointScores(np.zeros(num, dtype=bool), (reason,) * num, nan3, nan3, nan3,
                       np.full((num, 2), np.nan), nan, nan, nan, np.zeros(num, dtype=bool),
                       np.full(num, -1, dtype=np.int64))


def resolve_contacts(
    cloud: Cloud, queries: list[PointQuery], *, mask: np.ndarray | None = None,
    workspace: tuple[np.ndarray, np.ndarray] | None = None,
    max_off_surface_m: float = MAX_OFF_SURFACE_M,
) -> tuple[np.ndarray, np.ndarray, list[str | None]]:
    """(contacts (M, 3) camera frame, pixels (M, 2), reasons) of the queries: the
    reading at each query's pixel; a reason where there is none to score."""
    if cloud.depth_m is None or cloud.intrinsics is None or cloud.valid_mask is None:
        raise ValueError("scoring points needs the cloud's depth image and intrinsics")
    depth, valid = cloud.depth_m, cloud.valid_mask
    h, w = depth.shape
    T_cam_base = np.linalg.inv(cloud.T_base_cam)
    num = len(queries)
    contacts = np.full((num, 3), np.nan)
    pixels = np.full((num, 2), np.nan)
    reasons: list[str | None] = [None] * num
    rays = pixel_rays(cloud.intrinsics)
    for i, query in enumerate(queries):
        given_cam = None
        if query.position_m is not None:
            given_cam = transform_points(T_cam_base, np.asarray(query.position_m)[None])[0]
            if given_cam[2] <= 0:
                reasons[i] = REASON_BEHIND_CAMERA
                continue
            uv = project(given_cam[None], cloud.intrinsics)[0]
        else:
            uv = np.asarray(query.pixel_uv, dtype=np.float64)
        if not np.all(np.isfinite(uv)) or np.any(np.abs(uv) > max(w, h) * 2):
            reasons[i] = REASON_OUTSIDE_IMAGE
            continue
        u, v = int(np.rint(uv[0])), int(np.rint(uv[1]))
        if not (0 <= u < w and 0 <= v < h):
            reasons[i] = REASON_OUTSIDE_IMAGE
            continue
        pixels[i] = (u, v)
        if not valid[v, u] or not np.isfinite(depth[v, u]):
            reasons[i] = REASON_NO_READING
            continue
        if mask is not None and not mask[v, u]:
            reasons[i] = REASON_OUTSIDE_MASK
            continue
        point = rays[v, u].astype(np.float64) * float(depth[v, u])
        if given_cam is not None:
            off = float(np.linalg.norm(point - given_cam))
            if off > max_off_surface_m:
                reasons[i] = reason_off_surface(off)
                continue
        if workspace is not None:
            base = transform_points(cloud.T_base_cam, point[None])[0]
            if np.any(base < workspace[0]) or np.any(base > workspace[1]):
                reasons[i] = REASON_OUTSIDE_WORKSPACE
                continue
        contacts[i] = point
    return contacts, pixels, reasons


def score_points(
    cloud: Cloud,
    scene: Scene,
    queries: list[PointQuery],
    cup_radius_m: float,
    params: SuctionModelParams | None = None,
    *,
    mask: np.ndarray | None = None,
    workspace: tuple[np.ndarray, np.ndarray] | None = None,
) -> PointScores:
    """The analytic breakdown of each query on the observed surface; see the module
    docstring. A query that hits no surface is a row with ``valid`` False and a reason."""
    params = params or SuctionModelParams()
    contacts, pixels, reasons = resolve_contacts(cloud, queries, mask=mask,
                                                 workspace=workspace)
    num = len(queries)
    valid = np.array([r is None for r in reasons], dtype=bool)
    nan3 = np.full((num, 3), np.nan)
    normals, approaches = nan3.copy(), nan3.copy()
    seal, wrench, quality = (np.full(num, np.nan) for _ in range(3))
    collision = np.zeros(num, dtype=bool)
    instance = np.full(num, -1, dtype=np.int64)
    idx = np.flatnonzero(valid)
    if len(idx):
        assert cloud.depth_m is not None and cloud.intrinsics is not None
        # The surface and obstacles verification scores on: the scene's own.
        surface = scene.surface or DepthSurface(cloud.depth_m, cloud.intrinsics,
                                                cloud.valid_mask)
        obstacles = scene.obstacles
        instance[idx] = scene.instance_at_pixels(pixels[idx])
        T_cam_base = np.linalg.inv(cloud.T_base_cam)
        given = np.full((len(idx), 3), np.nan)
        for j, i in enumerate(idx.tolist()):
            if queries[i].approach is not None:
                a = np.asarray(queries[i].approach, dtype=np.float64)
                given[j] = transform_directions(T_cam_base, a[None])[0]
        has = np.all(np.isfinite(given), axis=1)
        given[has] /= np.linalg.norm(given[has], axis=1, keepdims=True)
        n, sc = score_observed(surface, obstacles, scene, contacts[idx], instance[idx],
                               cup_radius_m, params, approaches_cam=given)
        normals[idx] = n
        approaches[idx] = np.where(has[:, None], given, -n)
        seal[idx], wrench[idx], quality[idx] = sc.seal, sc.wrench, sc.quality
        collision[idx] = sc.collision > 0.5
    return PointScores(valid, tuple(reasons), contacts, normals, approaches, pixels, seal,
                       wrench, quality, collision, instance)
