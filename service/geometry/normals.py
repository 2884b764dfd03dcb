"""Surface normals, oriented toward the camera (the outward side of an observed surface).

Two estimators: Open3D's ``estimate_normals`` over a whole cloud (hybrid KD-tree
search), and a local plane fit evaluated only at query points (candidates), over the
neighbours the same hybrid search finds, which is cheaper when only a few hundred
normals are needed.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

#: Neighbours below which a plane fit is not trusted.
MIN_PLANE_FIT_NEIGHBORS = 3
_CAMERA_ORIGIN = np.zeros(3)


def orient_toward(normals: np.ndarray, points_m: np.ndarray, viewpoint_m: np.ndarray) -> np.ndarray:
    """Flip normals (N, 3) so each points toward ``viewpoint_m`` (3,) from its point."""
    to_view = np.asarray(viewpoint_m, dtype=points_m.dtype) - points_m
    flip = np.einsum("ij,ij->i", normals, to_view) < 0
    out = normals.copy()
    out[flip] = -out[flip]
    return out


#: Below this share of the largest eigenvalue gap, a covariance's smallest eigenvector
#: is taken from LAPACK instead of the closed form (nearly repeated eigenvalues).
_CLOSED_FORM_MIN_SEPARATION = 1e-3


def smallest_eigenvectors(cov: np.ndarray) -> np.ndarray:
    """Unit eigenvectors (N, 3) of the smallest eigenvalue of symmetric 3 x 3 matrices
    (N, 3, 3) float64, the normals of plane fits; their sign is arbitrary.

    The eigenvalue comes in closed form (the trigonometric solution of the
    characteristic cubic) and the eigenvector as the longest cross product of two rows
    of ``cov - lambda I``: some twenty array operations for the whole batch instead of
    one LAPACK call per matrix (about 7x faster at a thousand matrices). Where the
    smallest eigenvalue is nearly repeated (a neighbourhood on a line, a single point)
    that vector is ill-conditioned, and those matrices go to ``np.linalg.eigh``."""
    a = np.asarray(cov, dtype=np.float64).reshape(-1, 3, 3)
    if len(a) == 0:
        return np.zeros((0, 3))
    q = np.trace(a, axis1=1, axis2=2) / 3.0
    off = a[:, 0, 1] ** 2 + a[:, 0, 2] ** 2 + a[:, 1, 2] ** 2
    p2 = ((a[:, 0, 0] - q) ** 2 + (a[:, 1, 1] - q) ** 2 + (a[:, 2, 2] - q) ** 2
          + 2.0 * off)
    p = np.sqrt(p2 / 6.0)
    shifted = a - q[:, None, None] * np.eye(3)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.linalg.det(shifted / np.where(p > 0, p, 1.0)[:, None, None]) / 2.0
    phi = np.arccos(np.clip(r, -1.0, 1.0)) / 3.0
    smallest = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    middle = q + 2.0 * p * np.cos(phi - 2.0 * np.pi / 3.0)
    m = a - smallest[:, None, None] * np.eye(3)
    crosses = np.stack([np.cross(m[:, 0], m[:, 1]), np.cross(m[:, 0], m[:, 2]),
                        np.cross(m[:, 1], m[:, 2])], axis=1)
    norms = np.linalg.norm(crosses, axis=-1)
    best = np.argmax(norms, axis=1)
    rows = np.arange(len(a))
    longest = norms[rows, best]
    vectors = crosses[rows, best] / np.where(longest > 0, longest, 1.0)[:, None]
    # Separation of the smallest eigenvalue from the next, against the spread of all.
    spread = 2.0 * p * np.sqrt(3.0)
    ill = ~((middle - smallest) > _CLOSED_FORM_MIN_SEPARATION * spread) | ~(longest > 0)
    if np.any(ill):
        vectors[ill] = np.linalg.eigh(a[ill])[1][:, :, 0]
    return vectors


def estimate_normals(
    points_cam_m: np.ndarray,
    radius_m: float,
    max_nn: int,
    viewpoint_m: np.ndarray = _CAMERA_ORIGIN,
) -> np.ndarray:
    """Unit normals (N, 3) float32 of camera-frame points (N, 3), metres, by Open3D.

    PCA over the neighbours found by a hybrid search (at most ``max_nn`` within
    ``radius_m``), oriented toward ``viewpoint_m`` (default: the camera origin).
    Points without enough neighbours get the unit direction toward the viewpoint.
    """
    num = points_cam_m.shape[0]
    if num == 0:
        return np.zeros((0, 3), dtype=np.float32)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_cam_m.astype(np.float64)))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=max_nn))
    normals = np.asarray(cloud.normals)
    norm = np.linalg.norm(normals, axis=1)
    bad = ~np.isfinite(norm) | (norm < 0.5)
    if np.any(bad):
        to_view = np.asarray(viewpoint_m) - points_cam_m[bad]
        normals[bad] = to_view / np.maximum(np.linalg.norm(to_view, axis=1, keepdims=True), 1e-12)
    return orient_toward(normals, points_cam_m.astype(np.float64), viewpoint_m).astype(np.float32)


def hybrid_neighbours(points_m: np.ndarray, query_m: np.ndarray, radius_m: float,
                      max_nn: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``max_nn`` nearest of ``points_m`` (N, 3) within ``radius_m`` of each query
    point (M, 3): (indices (M, max_nn) int64, N where a slot is empty; counts (M,)
    int64). Open3D's batched hybrid search, the search of ``estimate_normals`` (the
    same neighbours), in one call for every query point."""
    points = np.ascontiguousarray(points_m, dtype=np.float64).reshape(-1, 3)
    query = np.ascontiguousarray(query_m, dtype=np.float64).reshape(-1, 3)
    num = len(points)
    if num == 0 or len(query) == 0 or max_nn <= 0:
        return np.full((len(query), max(max_nn, 0)), num, np.int64), np.zeros(len(query), np.int64)
    cpu = o3d.core.Device("CPU:0")
    search = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(points, o3d.core.float64, cpu))
    search.hybrid_index(radius_m)
    found, _, counts = search.hybrid_search(o3d.core.Tensor(query, o3d.core.float64, cpu),
                                            radius_m, max_nn)
    idx = found.numpy().astype(np.int64, copy=False).reshape(len(query), max_nn)
    counts = counts.numpy().astype(np.int64, copy=False).reshape(-1)
    idx = np.where(np.arange(max_nn) < counts[:, None], idx, num)
    return idx, counts


def plane_fit_normals(
    points_m: np.ndarray,
    query_m: np.ndarray,
    radius_m: float,
    max_nn: int,
    *,
    viewpoint_m: np.ndarray = _CAMERA_ORIGIN,
) -> tuple[np.ndarray, np.ndarray]:
    """Normals at query points (M, 3) from a plane fit to their neighbours in ``points_m``.

    The neighbours are the ``max_nn`` nearest within ``radius_m`` (``hybrid_neighbours``);
    the normal is the eigenvector of the smallest eigenvalue of their covariance,
    oriented toward ``viewpoint_m``. Returns (normals (M, 3) float32, neighbour counts
    (M,) int64); where fewer than ``MIN_PLANE_FIT_NEIGHBORS`` neighbours exist the
    normal is the direction toward the viewpoint.
    """
    query = np.asarray(query_m, dtype=np.float64).reshape(-1, 3)
    if query.shape[0] == 0:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.int64)
    data = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    idx, counts = hybrid_neighbours(data, query, radius_m, max_nn)
    # Per coordinate, the neighbours' values about the cloud's mean (small numbers, so
    # the second moments keep float64's precision), with a 0 appended: an empty slot
    # has index len(data) and adds nothing to the sums.
    centre = data.mean(axis=0) if len(data) else np.zeros(3)
    coords = [np.take(np.append(data[:, i] - centre[i], 0.0), idx) for i in range(3)]
    safe = np.maximum(counts, 1)
    means = [c.sum(axis=1) / safe for c in coords]
    cov = np.empty((len(query), 3, 3))
    for i in range(3):
        for j in range(i, 3):
            cov[:, i, j] = cov[:, j, i] = (np.einsum("mk,mk->m", coords[i], coords[j]) / safe
                                           - means[i] * means[j])
    normals = smallest_eigenvectors(cov)
    few = counts < MIN_PLANE_FIT_NEIGHBORS
    if np.any(few):
        to_view = np.asarray(viewpoint_m) - query[few]
        normals[few] = to_view / np.maximum(np.linalg.norm(to_view, axis=1, keepdims=True), 1e-12)
    return orient_toward(normals, query, viewpoint_m).astype(np.float32), counts


def depth_image_normals(
    depth_m: np.ndarray,
    rays: np.ndarray,
    pixels_uv: np.ndarray,
    step_px: int,
    max_jump_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Normals at given pixels from central differences on the depth image.

    For pixel (u, v) the normal is (P(u+s, v) - P(u-s, v)) x (P(u, v+s) - P(u, v-s)),
    s = ``step_px``, P the back-projected reading; oriented toward the camera. Cheap
    (four reads per pixel), noisier than a neighbourhood PCA. A normal is invalid where
    a neighbour has no reading or its depth jumps by more than ``max_jump_m`` from the
    centre: that marks depth discontinuities, where one object ends and another begins.

    Args:
        depth_m: (H, W) depth, metres, NaN where no reading.
        rays: (H, W, 3) ``pixel_rays`` of the camera.
        pixels_uv: (N, 2) pixel coordinates (integers as floats).

    Returns:
        (normals (N, 3) float32 unit, camera frame; valid (N,) bool).
    """
    height, width = depth_m.shape
    u = np.rint(pixels_uv[:, 0]).astype(np.int64)
    v = np.rint(pixels_uv[:, 1]).astype(np.int64)
    s = step_px

    def point(du: int, dv: int) -> tuple[np.ndarray, np.ndarray]:
        uu = np.clip(u + du, 0, width - 1)
        vv = np.clip(v + dv, 0, height - 1)
        z = depth_m[vv, uu]
        return rays[vv, uu] * z[:, None], z

    centre_z = depth_m[v, u]
    (px, zx), (mx, zmx) = point(s, 0), point(-s, 0)
    (py, zy), (my, zmy) = point(0, s), point(0, -s)
    normals = np.cross(px - mx, py - my)
    with np.errstate(invalid="ignore"):
        valid = np.all(np.isfinite(normals), axis=1)
        for z in (zx, zmx, zy, zmy):
            valid &= np.abs(z - centre_z) <= max_jump_m
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    valid &= norm[:, 0] > 0
    normals = np.where(valid[:, None], normals / np.where(norm > 0, norm, 1.0), 0.0)
    centre = rays[v, u] * centre_z[:, None]
    flip = np.einsum("ij,ij->i", normals, centre) > 0
    normals[flip] *= -1
    return normals.astype(np.float32), valid
