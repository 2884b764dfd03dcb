"""Farthest point sampling (FPS), indices in selection order.

Open3D's ``farthest_point_down_sample`` returns the chosen points in index order, which
loses the order of selection; the learned network needs that order (its input points
are given in FPS order, and it takes prefixes as set-abstraction centroids), so we keep
our own greedy loop. The prefix property follows: the first k indices of an FPS order
of n are the FPS order of k (same start, deterministic ties: lowest index wins).
"""

from __future__ import annotations

import numpy as np


def farthest_point_sampling(points: np.ndarray, n: int, start_index: int = 0) -> np.ndarray:
    """Greedy FPS: ``n`` indices into ``points`` (N, 3), in selection order, int64.

    The first index is ``start_index``; each next one is the point farthest (Euclidean)
    from all chosen so far. O(N * n) time, O(N) memory. ``n`` must not exceed N.
    """
    points = np.asarray(points)
    num = points.shape[0]
    if n < 0 or n > num:
        raise ValueError(f"cannot sample {n} of {num} points")
    if n == 0:
        return np.empty(0, dtype=np.int64)
    if not 0 <= start_index < num:
        raise ValueError(f"start_index {start_index} out of range for {num} points")
    # Separate contiguous coordinate columns make the inner update several times faster
    # than (N, 3) row arithmetic.
    cols = [np.ascontiguousarray(points[:, k], dtype=np.float32) for k in range(points.shape[1])]
    selected = np.empty(n, dtype=np.int64)
    min_sq = np.full(num, np.inf, dtype=np.float32)
    sq = np.empty(num, dtype=np.float32)
    tmp = np.empty(num, dtype=np.float32)
    current = int(start_index)
    for i in range(n):
        selected[i] = current
        np.subtract(cols[0], cols[0][current], out=sq)
        np.multiply(sq, sq, out=sq)
        for col in cols[1:]:
            np.subtract(col, col[current], out=tmp)
            np.multiply(tmp, tmp, out=tmp)
            np.add(sq, tmp, out=sq)
        np.minimum(min_sq, sq, out=min_sq)
        current = int(np.argmax(min_sq))
    return selected


def fps_with_padding(
    points: np.ndarray, n: int, rng: np.random.Generator | None = None
) -> np.ndarray:
    """FPS order of exactly ``n`` indices (int64), repeating when fewer points exist.

    With N >= n: FPS of n from a start chosen by ``rng`` (index 0 without one). With
    N < n: the full FPS order of all N points, then that order repeated cyclically, so
    every prefix of length <= N is still an FPS prefix. N = 0 gives an empty array.
    """
    num = np.asarray(points).shape[0]
    if num == 0 or n <= 0:
        return np.empty(0, dtype=np.int64)
    start = int(rng.integers(num)) if rng is not None else 0
    order = farthest_point_sampling(points, min(n, num), start_index=start)
    if num >= n:
        return order
    return np.resize(order, n).astype(np.int64)
