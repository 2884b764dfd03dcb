"""Point-cloud filters: depth range, workspace box, voxel downsampling, outlier removal.

Every filter returns a boolean mask or an index array instead of filtered copies, so the
caller applies the same selection to every per-point array it carries (points in both
frames, pixels, normals) and they stay aligned.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from service.compiled import compiled

#: KD-tree queries use both cores of the serving machine.
KDTREE_WORKERS = -1
#: Resolution of the "distance to the voxel centre" tie-break of voxel_downsample.
_CENTRE_RANK_LEVELS = 1023


def depth_range_mask(depth_m: np.ndarray, near_m: float, far_m: float) -> np.ndarray:
    """(H, W) bool: depth is a reading and ``near_m <= depth <= far_m`` (metres)."""
    # Bounds beyond the image's dtype (any finite float is a valid request) are clipped
    # to it, so the comparison never overflows a float32 image.
    top = float(np.finfo(depth_m.dtype).max) if depth_m.dtype.kind == "f" else np.inf
    near_m, far_m = min(float(near_m), top), min(float(far_m), top)
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth_m) & (depth_m > 0) & (depth_m >= near_m) & (depth_m <= far_m)


def box_mask(points_m: np.ndarray, lo_m: np.ndarray, hi_m: np.ndarray) -> np.ndarray:
    """(N,) bool: points (N, 3) inside the axis-aligned box [lo, hi] (same frame, metres)."""
    lo = np.asarray(lo_m, dtype=points_m.dtype)
    hi = np.asarray(hi_m, dtype=points_m.dtype)
    return np.all((points_m >= lo) & (points_m <= hi), axis=1)


def voxel_downsample(points_m: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """One real point per occupied voxel: the one nearest the centre of its voxel.

    Args:
        points_m: (N, 3) float, metres, any frame.
        voxel_size_m: edge of the cubic voxels (grid anchored at the origin of the frame).

    Returns:
        (K,) int64 indices into ``points_m``, ascending (so the input order, e.g. the
        row-major pixel order of a back-projected image, is kept).

    The distance to the centre is compared at ``_CENTRE_RANK_LEVELS`` levels; of points
    equally near it the first in the input wins, so the choice is the same on every
    machine (an unstable sort's tie order is not).
    """
    num = points_m.shape[0]
    if num == 0 or voxel_size_m <= 0:
        return np.arange(num, dtype=np.int64)
    per_voxel = (_CENTRE_RANK_LEVELS + 1) * num
    cells, rank, spans = _voxel_cells(np.asarray(points_m), float(voxel_size_m),
                                      _CENTRE_RANK_LEVELS)
    # Voxel keys as mixed-radix numbers of the three cell indices (from their minima).
    if int(np.prod(spans.astype(object))) >= np.iinfo(np.int64).max // per_voxel:
        keys = (cells[:, 0] * spans[1] + cells[:, 1]) * spans[2] + cells[:, 2]
        order = np.lexsort((np.arange(num), rank, keys))
        sorted_keys = keys[order]
        first = np.r_[True, sorted_keys[1:] != sorted_keys[:-1]]
        rows = order[first]
    else:
        # Squared distance to the voxel centre is in [0, 0.75] voxel units; quantised, it
        # and then the input position break ties inside a voxel, all packed into one
        # integer whose plain sort (several times faster than an argsort) groups the
        # voxels. The voxel's winner is the smallest packed key it holds, so each run of
        # consecutive points in one voxel (a back-projected image's row crosses a voxel
        # in a few pixels) need only send its smallest to the sort: the same rows, for a
        # sort of a third to a half as many keys.
        packed = np.sort(_packed_run_minima(cells, rank, spans, _CENTRE_RANK_LEVELS))
        sorted_keys = packed // per_voxel
        first = np.r_[True, sorted_keys[1:] != sorted_keys[:-1]]
        rows = packed[first] % num
    keep = np.zeros(num, dtype=bool)
    keep[rows] = True
    return np.flatnonzero(keep)


@compiled
def _voxel_cells(points: np.ndarray, voxel_size_m: float, levels: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """((N, 3) int64 voxel cell of each point counted from the smallest along each axis,
    (N,) int64 its squared distance to the cell's centre quantised to ``levels`` over
    [0, 0.75] voxel units, (3,) int64 the cells' span along each axis)."""
    num = points.shape[0]
    cells = np.empty((num, 3), dtype=np.int64)
    rank = np.empty(num, dtype=np.int64)
    low = np.full(3, np.iinfo(np.int64).max, dtype=np.int64)
    high = np.full(3, np.iinfo(np.int64).min, dtype=np.int64)
    scale = levels / 0.75
    for i in range(num):
        dist_sq = 0.0
        for axis in range(3):
            scaled = np.float64(points[i, axis]) / voxel_size_m
            cell = np.floor(scaled)
            offset = scaled - cell - 0.5
            dist_sq += offset * offset
            c = np.int64(cell)
            cells[i, axis] = c
            low[axis] = min(low[axis], c)
            high[axis] = max(high[axis], c)
        rank[i] = np.int64(dist_sq * scale)
    for i in range(num):
        for axis in range(3):
            cells[i, axis] -= low[axis]
    return cells, rank, high - low + 1


@compiled
def _packed_run_minima(cells: np.ndarray, rank: np.ndarray, spans: np.ndarray, levels: int
                       ) -> np.ndarray:
    """(R,) int64 the smallest packed key (voxel, rank, input position) of each run of
    consecutive points in one voxel."""
    num = cells.shape[0]
    out = np.empty(num, dtype=np.int64)
    runs = 0
    previous = -1
    for i in range(num):
        key = (cells[i, 0] * spans[1] + cells[i, 1]) * spans[2] + cells[i, 2]
        packed = (key * (levels + 1) + rank[i]) * num + i
        if key != previous:
            out[runs] = packed
            runs += 1
            previous = key
        elif packed < out[runs - 1]:
            out[runs - 1] = packed
    return out[:runs].copy()


def _o3d_cloud(points_m: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_m.astype(np.float64)))


def _mask_from_indices(num: int, kept: list[int]) -> np.ndarray:
    mask = np.zeros(num, dtype=bool)
    mask[np.asarray(kept, dtype=np.int64)] = True
    return mask


def statistical_outlier_mask(
    points_m: np.ndarray, num_neighbors: int, std_ratio: float
) -> np.ndarray:
    """(N,) bool keep-mask: drop points whose mean distance to their ``num_neighbors``
    nearest neighbours exceeds the cloud's mean of that distance by ``std_ratio`` std.

    Open3D's ``remove_statistical_outlier`` (about 1.5x faster here than a scipy
    KD-tree query of the same neighbours).
    """
    num = points_m.shape[0]
    if num <= num_neighbors:
        return np.ones(num, dtype=bool)
    _, kept = _o3d_cloud(points_m).remove_statistical_outlier(num_neighbors, std_ratio)
    return _mask_from_indices(num, kept)


def radius_outlier_mask(points_m: np.ndarray, radius_m: float, min_neighbors: int) -> np.ndarray:
    """(N,) bool keep-mask: keep points with at least ``min_neighbors`` other points
    within ``radius_m`` (metres)."""
    num = points_m.shape[0]
    if num == 0:
        return np.ones(0, dtype=bool)
    counts = cKDTree(points_m).query_ball_point(
        points_m, r=radius_m, return_length=True, workers=KDTREE_WORKERS
    )
    return (np.asarray(counts) - 1) >= min_neighbors
