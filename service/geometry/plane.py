"""Dominant plane (table, bin floor) by RANSAC, vectorised over hypotheses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Points drawn per RANSAC round at most (the inlier count of every hypothesis is taken
#: over this subsample; the final plane is refitted on all inliers).
RANSAC_SUBSAMPLE = 2000


@dataclass(frozen=True)
class Plane:
    """n . p + d = 0 with ``normal`` (3,) unit; ``inliers`` (N,) bool over the input."""

    normal: np.ndarray
    offset: float
    inliers: np.ndarray

    def signed_distance(self, points_m: np.ndarray) -> np.ndarray:
        """(N,) signed distance of points (N, 3), metres, positive on the normal's side."""
        points = np.asarray(points_m, dtype=np.float64)
        return np.einsum("ij,j->i", points, self.normal) + self.offset


def fit_plane_lstsq(points_m: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane through points (N >= 3, 3): (unit normal, offset), the normal
    toward the origin where the plane misses it (offset >= 0).

    The normal is the scatter matrix's eigenvector of the smallest eigenvalue (the last
    right singular vector of the centred points, from a 3 x 3 problem)."""
    p = np.asarray(points_m, dtype=np.float64)
    centroid = p.mean(axis=0)
    centred = p - centroid
    _, vecs = np.linalg.eigh(centred.T @ centred)
    normal = vecs[:, 0]
    offset = float(-normal @ centroid)
    return (-normal, -offset) if offset < 0 else (normal, offset)


def dominant_plane(
    points_m: np.ndarray,
    distance_m: float,
    rng: np.random.Generator,
    *,
    iterations: int = 200,
    min_inlier_fraction: float = 0.1,
) -> Plane | None:
    """The plane with the most points within ``distance_m``, or None when the best one
    holds fewer than ``min_inlier_fraction`` of the points (or N < 3).

    Hypotheses from ``iterations`` random point triples (drawn with ``rng``) are scored
    together on a subsample; the winner is refitted by least squares on its inliers.
    """
    p = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    num = len(p)
    if num < 3:
        return None
    sub = p if num <= RANSAC_SUBSAMPLE else p[rng.choice(num, RANSAC_SUBSAMPLE, replace=False)]
    triples = sub[rng.integers(0, len(sub), size=(iterations, 3))]
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-12
    if not np.any(ok):
        return None
    normals = normals[ok] / norm[ok, None]
    offsets = -np.einsum("ij,ij->i", normals, triples[ok, 0])
    # einsum, not ``@``: this thin product is faster without BLAS threads.
    counts = (np.abs(np.einsum("ij,kj->ik", sub, normals) + offsets) <= distance_m).sum(axis=0)
    best = int(np.argmax(counts))
    inliers = np.abs(np.einsum("ij,j->i", p, normals[best]) + offsets[best]) <= distance_m
    if inliers.sum() < max(3, min_inlier_fraction * num):
        return None
    normal, offset = fit_plane_lstsq(p[inliers])
    inliers = np.abs(np.einsum("ij,j->i", p, normal) + offset) <= distance_m
    return Plane(normal=normal, offset=offset, inliers=inliers)


def camera_facing_plane(
    points_m: np.ndarray,
    distance_m: float,
    rng: np.random.Generator,
    *,
    iterations: int = 200,
    min_inlier_fraction: float = 0.1,
) -> Plane | None:
    """``dominant_plane`` of camera-frame points, its normal oriented toward the camera
    at the origin (n . 0 + d > 0), or None."""
    plane = dominant_plane(points_m, distance_m, rng, iterations=iterations,
                           min_inlier_fraction=min_inlier_fraction)
    if plane is not None and plane.offset < 0:
        plane = Plane(normal=-plane.normal, offset=-plane.offset, inliers=plane.inliers)
    return plane


def is_support(
    plane: Plane,
    points_m: np.ndarray,
    up: np.ndarray | None,
    distance_m: float,
    *,
    max_tilt_deg: float = 30.0,
    max_below_fraction: float = 0.05,
) -> bool:
    """Whether ``plane`` can be what ``points_m`` (N, 3) rest on: within ``max_tilt_deg``
    of ``up`` (not checked when None) and at most ``max_below_fraction`` of the points
    more than ``2 * distance_m`` beneath it, on the side away from ``up`` (or from the
    plane's own normal when ``up`` is None). A large object's top face seen with the
    table around it is not a support."""
    side = 1.0
    if up is not None:
        up = np.asarray(up, dtype=np.float64)
        cos = float(plane.normal @ up) / max(float(np.linalg.norm(up)), 1e-12)
        if np.degrees(np.arccos(min(1.0, abs(cos)))) > max_tilt_deg:
            return False
        side = 1.0 if cos >= 0 else -1.0
    below = np.mean(plane.signed_distance(points_m) * side < -2.0 * distance_m)
    return bool(below <= max_below_fraction)


def find_support(
    points_cam_m: np.ndarray,
    up_cam: np.ndarray | None,
    distance_m: float,
    rng: np.random.Generator,
    *,
    iterations: int = 200,
    min_inlier_fraction: float = 0.1,
    max_tilt_deg: float = 30.0,
    max_below_fraction: float = 0.05,
) -> Plane | None:
    """The supporting surface (table, bin floor) of a camera-frame view, or None: the
    ``camera_facing_plane`` of ``points_cam_m`` (N, 3) when ``is_support`` accepts it."""
    points = np.asarray(points_cam_m, dtype=np.float64).reshape(-1, 3)
    plane = camera_facing_plane(points, distance_m, rng, iterations=iterations,
                                min_inlier_fraction=min_inlier_fraction)
    if plane is None or not is_support(plane, points, up_cam, distance_m,
                                       max_tilt_deg=max_tilt_deg,
                                       max_below_fraction=max_below_fraction):
        return None
    return plane
