"""Ranking of scored grasp candidates: exclude regions, approach cone, min separation,
top_k. Positions and directions are in the base frame (the camera frame when no
camera_to_base was given, where base = camera)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from service.types import ExcludeSphere

#: Default reference direction of ``max_approach_angle_deg``: straight down (base -z).
DEFAULT_APPROACH_AXIS = np.array([0.0, 0.0, -1.0])


def excluded_mask(positions_m: np.ndarray, exclude: Sequence[ExcludeSphere]) -> np.ndarray:
    """(N,) bool: True for positions (N, 3) inside (or on) any exclusion sphere."""
    positions = np.asarray(positions_m, dtype=np.float64).reshape(-1, 3)
    out = np.zeros(len(positions), dtype=bool)
    for sphere in exclude:
        centre = np.asarray(sphere.center_base_m, dtype=np.float64).reshape(3)
        offsets = positions - centre
        # Only points inside the sphere's bounding box are squared: a far-away centre
        # (any finite coordinate is schema-valid) must not overflow.
        near = np.all(np.abs(offsets) <= sphere.radius_m, axis=1)
        out[near] |= np.sum(offsets[near] ** 2, axis=1) <= sphere.radius_m**2
    return out


def approach_cone_mask(
    approaches: np.ndarray, max_angle_deg: float, axis: np.ndarray | None = None
) -> np.ndarray:
    """(N,) bool: True where the approach (N, 3, unit) is within ``max_angle_deg`` of
    ``axis`` (default straight down)."""
    axis = DEFAULT_APPROACH_AXIS if axis is None else np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    a = np.asarray(approaches, dtype=np.float64).reshape(-1, 3)
    cos = (a @ axis) / np.maximum(np.linalg.norm(a, axis=1), 1e-12)
    # A tiny slack so that a grasp exactly on the cone's edge is kept despite rounding.
    return cos >= math.cos(math.radians(max_angle_deg)) - 1e-12


def separated_order(
    positions_m: np.ndarray, order: np.ndarray, min_separation_m: float, limit: int
) -> np.ndarray:
    """Greedy non-maximum suppression: walk ``order`` (best first) and keep a candidate
    only if it is at least ``min_separation_m`` from every kept one; stop at ``limit``."""
    positions = np.asarray(positions_m, dtype=np.float64).reshape(-1, 3)
    kept: list[int] = []
    kept_pos = np.empty((limit, 3))
    sep_sq = min_separation_m**2
    for idx in order:
        if len(kept) >= limit:
            break
        if kept:
            d = kept_pos[: len(kept)] - positions[idx]
            if np.min(np.einsum("ij,ij->i", d, d)) < sep_sq:
                continue
        kept_pos[len(kept)] = positions[idx]
        kept.append(int(idx))
    return np.asarray(kept, dtype=np.int64)


def spread_order(
    scores: np.ndarray, order: np.ndarray, groups: np.ndarray, decay: float
) -> np.ndarray:
    """Re-walk ``order`` so that the fallback list alternates between groups (object
    instances): each pick's score is scaled by ``decay`` ** (picks already taken from its
    group); the highest scaled score goes next. Group -1 is a group of its own per item.
    Returns a permutation of ``order``."""
    order = np.asarray(order, dtype=np.int64)
    if len(order) <= 1 or decay >= 1.0:
        return order
    g = np.asarray(groups, dtype=np.int64)[order]
    g = np.where(g < 0, -1 - np.arange(len(order)), g)
    _, g = np.unique(g, return_inverse=True)
    base = np.asarray(scores, dtype=np.float64)[order]
    used = np.zeros(int(g.max()) + 1, dtype=np.int64)
    taken = np.zeros(len(order), dtype=bool)
    out = np.empty(len(order), dtype=np.int64)
    for k in range(len(order)):
        eff = np.where(taken, -np.inf, base * decay ** used[g])
        j = int(np.argmax(eff))  # first maximum: ties keep the input order
        out[k] = order[j]
        taken[j] = True
        used[g[j]] += 1
    return out


def rank_grasps(
    positions_m: np.ndarray,
    approaches: np.ndarray,
    scores: np.ndarray,
    *,
    top_k: int,
    min_separation_m: float | None = None,
    exclude: Sequence[ExcludeSphere] = (),
    max_approach_angle_deg: float | None = None,
    approach_axis: np.ndarray | None = None,
    groups: np.ndarray | None = None,
    group_decay: float = 1.0,
) -> np.ndarray:
    """Indices (<= top_k,) int64 of the returned grasps, best first.

    Candidates inside an ``exclude`` sphere or outside the approach cone are dropped;
    the rest are sorted by score (descending; ties keep the input order) and thinned
    so that no two returned grasps are closer than ``min_separation_m``. With ``groups``
    (N,) (the object instance of each candidate) the order is spread across them by
    ``spread_order`` with ``group_decay``.
    """
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    keep = np.isfinite(scores)
    if exclude:
        keep &= ~excluded_mask(positions_m, exclude)
    if max_approach_angle_deg is not None:
        keep &= approach_cone_mask(approaches, max_approach_angle_deg, approach_axis)
    candidates = np.flatnonzero(keep)
    order = candidates[np.argsort(-scores[candidates], kind="stable")]
    if groups is not None:
        order = spread_order(scores, order, groups, group_decay)
    if min_separation_m is None or min_separation_m <= 0:
        return order[:top_k].astype(np.int64)
    return separated_order(positions_m, order, min_separation_m, top_k)
