"""The scene model's compiled loops against what they replaced: ``connected_labels``
against scipy's ``connected_components`` (the same labels, numbered the same way), the
pixel-to-instance lookup against its array formulation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from service.scene.components import connected_labels


def _scipy_labels(num: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    graph = coo_matrix((np.ones(len(a), dtype=np.int8), (a, b)), shape=(num, num))
    return connected_components(graph, directed=False)[1]


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 60).flatmap(lambda n: st.tuples(
    st.just(n), st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)),
                         max_size=3 * n))))
def test_labels_equal_scipys_connected_components(graph) -> None:
    num, edges = graph
    a = np.array([e[0] for e in edges], dtype=np.int64)
    b = np.array([e[1] for e in edges], dtype=np.int64)
    np.testing.assert_array_equal(connected_labels(num, a, b), _scipy_labels(num, a, b))


def test_a_grid_graph_of_many_components() -> None:
    """A 120 x 160 grid whose cells link to their right and lower neighbours at random,
    as the scene model's links do."""
    rng = np.random.default_rng(0)
    h, w = 120, 160
    ids = np.arange(h * w).reshape(h, w)
    a = np.concatenate([ids[:, :-1].ravel(), ids[:-1, :].ravel()])
    b = np.concatenate([ids[:, 1:].ravel(), ids[1:, :].ravel()])
    keep = rng.random(len(a)) < 0.45
    labels = connected_labels(h * w, a[keep], b[keep])
    np.testing.assert_array_equal(labels, _scipy_labels(h * w, a[keep], b[keep]))
    assert 100 < labels.max() < h * w


def test_edge_ends_of_different_lengths_or_outside_the_graph_are_refused() -> None:
    with pytest.raises(ValueError, match="differ in length"):
        connected_labels(3, np.array([0, 1]), np.array([1]))
    for a, b in (([0, 3], [1, 2]), ([0, -1], [1, 2])):
        with pytest.raises(ValueError, match="outside the graph"):
            connected_labels(3, np.array(a), np.array(b))


def _reference_instance_at(uv: np.ndarray, labels: np.ndarray, stride: float) -> np.ndarray:
    """``Scene.instance_at_pixels`` as array passes (the formulation it replaced)."""
    from scipy import ndimage

    h, w = labels.shape
    ok = np.all(np.isfinite(uv), axis=1)
    g = np.where(ok[:, None], uv, 0.0) / stride
    col = np.clip(np.rint(g[:, 0]), 0, w - 1).astype(np.int64)
    row = np.clip(np.rint(g[:, 1]), 0, h - 1).astype(np.int64)
    best = np.where(ok, labels[row, col], -1)
    next_to = ndimage.binary_dilation(labels >= 0, np.ones((3, 3), bool))
    miss = np.flatnonzero(ok & (best < 0) & next_to[row, col])
    gm = g[miss]
    sub = np.full(len(miss), -1, dtype=np.int64)
    sub_d = np.full(len(miss), np.inf)
    for cu in (np.floor(gm[:, 0]), np.ceil(gm[:, 0])):
        for cv in (np.floor(gm[:, 1]), np.ceil(gm[:, 1])):
            lab = labels[np.clip(cv, 0, h - 1).astype(np.int64),
                         np.clip(cu, 0, w - 1).astype(np.int64)]
            d = (cu - gm[:, 0]) ** 2 + (cv - gm[:, 1]) ** 2
            take = (lab >= 0) & (d < sub_d)
            sub[take], sub_d[take] = lab[take], d[take]
    best[miss] = sub
    return best


def test_the_compiled_instance_lookup_equals_the_array_passes() -> None:
    """Pixels on, beside and between instances, on half-cell ties, off the image, far
    off it and NaN."""
    from service.scene.model import _instance_at

    rng = np.random.default_rng(4)
    labels = np.full((60, 80), -1, dtype=np.int64)
    for k in range(6):
        r, c = rng.integers(0, 55), rng.integers(0, 75)
        labels[r:r + rng.integers(2, 12), c:c + rng.integers(2, 12)] = k
    uv = np.concatenate([
        rng.uniform(-20, 340, (4000, 2)),
        rng.integers(0, 80, (500, 2)) * 4.0 + 2.0,  # exactly between two cells
        np.array([[np.nan, 3.0], [5.0, np.inf], [1e30, -1e30], [-7.0, 1e12]]),
    ])
    got = _instance_at(uv, labels, 4.0)
    np.testing.assert_array_equal(got, _reference_instance_at(uv, labels, 4.0))
    assert np.any(got >= 0) and np.any(got < 0)


def _reference_grid_normals(points: np.ndarray, z: np.ndarray, discontinuity_m: float):
    """The scene grid's normals as array passes (the formulation they replaced)."""
    h, w = z.shape
    dx = np.full((h, w, 3), np.nan)
    dx[:, 1:-1] = points[:, 2:] - points[:, :-2]
    dy = np.full((h, w, 3), np.nan)
    dy[1:-1] = points[2:] - points[:-2]
    normals = np.cross(dx, dy)
    n0, n1, n2 = normals[..., 0], normals[..., 1], normals[..., 2]
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(n0) & np.isfinite(n1) & np.isfinite(n2)
        step = np.abs(z[:, 1:] - z[:, :-1]) <= discontinuity_m
        ok[:, :-1] &= step
        ok[:, 1:] &= step
        step = np.abs(z[1:] - z[:-1]) <= discontinuity_m
        ok[:-1] &= step
        ok[1:] &= step
    normals[~ok] = 0.0
    norm = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    ok &= norm > 0
    normals /= np.where(ok, norm, 1.0)[..., None]
    seen = np.nan_to_num(points)
    away = n0 * seen[..., 0] + n1 * seen[..., 1] + n2 * seen[..., 2] > 0
    normals *= np.where(away, -1.0, 1.0)[..., None]
    return normals, ok


def _rendered_grid(eye: list[float], dropout: float, seed: int, streak: bool = False
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(points (h, w, 3), depths (h, w)) of a box and a can on a table rendered at
    640 x 480 with 1 mm noise and dropouts, at the scene grid's stride of 4 (NaN where
    no reading); ``streak``: a column of missing depth as well."""
    from service.geometry.camera import CameraIntrinsics, strided_rays
    from service.geometry.synthetic import Box, Cylinder, Scene, look_at, render_depth

    intr = CameraIntrinsics(fx=600.0, fy=600.0, cx=319.5, cy=239.5, width=640, height=480)
    scene = Scene(boxes=(Box(center_m=(0.0, 0.0, 0.05), size_m=(0.15, 0.1, 0.1)),),
                  cylinders=(Cylinder((0.12, 0.08), 0.035, 0.12),))
    rng = np.random.default_rng(seed)
    depth = render_depth(scene, intr, look_at(eye, [0.0, 0.0, 0.0]))
    depth = depth + rng.normal(0.0, 0.001, depth.shape)
    depth[rng.random(depth.shape) < dropout] = np.nan
    if streak:
        depth[:, 300:304] = np.nan
    z = depth[::4, ::4].astype(np.float64)
    return strided_rays(intr, 4) * z[..., None], z


def test_the_compiled_grid_normals_equal_the_array_passes() -> None:
    """A rendered box and can with noise, holes and a depth step, at the scene grid's
    stride: the same normals and known cells bit for bit."""
    from service.scene.model import _grid_normals

    points, z = _rendered_grid([0.2, -0.3, 0.6], 0.05, seed=8)
    normals, ok = _grid_normals(points, z, 0.02)
    want_normals, want_ok = _reference_grid_normals(points, z, 0.02)
    np.testing.assert_array_equal(ok, want_ok)
    np.testing.assert_array_equal(normals, want_normals)
    assert 0.3 < ok.mean() < 1.0


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_compiled_plane_votes_equal_the_array_counts(dtype) -> None:
    """RANSAC's votes per hypothesis, with distances on and next to the thresholds."""
    from service.scene.model import _plane_votes

    rng = np.random.default_rng(6)
    tau = 0.006
    dist = rng.normal(0.0, 0.01, (500, 64)).astype(dtype)
    dist[::7, ::3] = dtype(tau)
    dist[1::7, ::5] = dtype(-3.0 * tau)
    dist[2::11, ::2] = np.nextafter(dtype(tau), dtype(1.0))
    inside, under = _plane_votes(dist, dtype(tau), dtype(-3.0 * tau))
    np.testing.assert_array_equal(inside, np.count_nonzero(np.abs(dist) <= tau, axis=0))
    np.testing.assert_array_equal(under, np.count_nonzero(dist < -3.0 * tau, axis=0))


def _reference_links(points, normals, normal_ok, link, slant, roi, hole, ls, lsu, sin_tol,
                     min_slant, bridges):
    """The components' links as array passes over the neighbour pairs (the formulation
    they replaced): (a, b) flat cell ids."""
    h, w = roi.shape
    ids = np.arange(h * w).reshape(h, w)
    rows, cols = [], []
    for a, b in (((slice(None), slice(None, -1)), (slice(None), slice(1, None))),
                 ((slice(None, -1), slice(None)), (slice(1, None), slice(None)))):
        both = roi[a] & roi[b]
        ia, ib = ids[a][both], ids[b][both]
        d = points[ib] - points[ia]
        dist = np.sqrt(np.einsum("ij,ij->i", d, d))
        base = np.minimum(link[ia], link[ib])
        unit = d / np.where(dist > 0, dist, 1.0)[:, None]
        convexity = np.einsum("ij,ij->i", normals[ib] - normals[ia], unit)
        known = normal_ok[ia] & normal_ok[ib]
        close = dist <= lsu * base / ls
        reach = base / np.maximum(np.minimum(slant[ia], slant[ib]), min_slant)
        linked = np.where(known, (dist <= reach) & (convexity >= -sin_tol),
                          (dist <= base) & close)
        rows.append(ia[linked])
        cols.append(ib[linked])
    for k in range(2, bridges + 1):
        for axis in (0, 1):
            a = (slice(None), slice(None, -k)) if axis else (slice(None, -k), slice(None))
            b = (slice(None), slice(k, None)) if axis else (slice(k, None), slice(None))
            pair = roi[a] & roi[b]
            for j in range(1, k):
                m = (slice(None), slice(j, j - k)) if axis else (slice(j, j - k), slice(None))
                pair &= hole[m]
            ia, ib = ids[a][pair], ids[b][pair]
            d = points[ib] - points[ia]
            with np.errstate(invalid="ignore"):
                near = np.sqrt(np.einsum("ij,ij->i", d, d)) <= k * np.minimum(link[ia], link[ib])
            rows.append(ia[near])
            cols.append(ib[near])
    return np.concatenate(rows), np.concatenate(cols)


def test_the_compiled_component_links_equal_the_array_passes() -> None:
    """The scene model's own grid of a rendered box, can and table with noise, dropout
    streaks and holes: the same set of links."""
    import math

    from service.scene.model import MIN_SLANT_COS, _component_links, _grid_normals

    # A dropout streak the bridges cross.
    points, z = _rendered_grid([0.25, -0.3, 0.55], 0.08, seed=12, streak=True)
    rng = np.random.default_rng(12)
    normals, normal_ok = _grid_normals(points, z, 0.02)
    valid = np.isfinite(z)
    roi = valid & (rng.random(z.shape) < 0.9)
    link = np.maximum(0.004, 2.5 * z * 4 / 600.0)
    flat = points.reshape(-1, 3)
    slant = np.zeros(z.size)
    cells = np.flatnonzero(roi.reshape(-1))
    view = -flat[cells] / np.linalg.norm(flat[cells], axis=1)[:, None]
    slant[cells] = np.abs(np.einsum("ij,ij->i", view, normals.reshape(-1, 3)[cells]))
    args = (flat, normals.reshape(-1, 3), normal_ok.reshape(-1), link.reshape(-1), slant,
            roi, ~valid, 2.5, 1.5, math.sin(math.radians(15.0)), MIN_SLANT_COS, 3)
    got = set(zip(*(e.tolist() for e in _component_links(*args)), strict=True))
    want = set(zip(*(e.tolist() for e in _reference_links(*args)), strict=True))
    assert got == want
    assert len(got) > 5000


@pytest.mark.parametrize("steps", [1, 2, 4])
def test_cells_within_steps_are_scipys_dilation(steps: int) -> None:
    from scipy import ndimage

    from service.scene.model import _within_steps

    rng = np.random.default_rng(steps)
    for shape, share in (((23, 31), 0.03), ((7, 5), 0.2), ((1, 9), 0.3), ((12, 12), 0.0)):
        mask = rng.random(shape) < share
        mask[rng.integers(0, shape[0]), rng.integers(0, shape[1])] |= share > 0
        np.testing.assert_array_equal(_within_steps(mask, steps),
                                      ndimage.binary_dilation(mask, iterations=steps))


def test_the_compiled_border_and_touch_links_equal_the_array_passes() -> None:
    """``_cut_by_border``'s links between close neighbours and ``_touch_groups``' links
    between touching instances, on a rendered grid with holes, against their array
    formulations: the same sets of edges."""
    from service.scene.model import _close_neighbours, _touching_instances

    points, z = _rendered_grid([0.2, -0.35, 0.5], 0.05, seed=21)
    h, w = z.shape
    rng = np.random.default_rng(21)
    mask = np.isfinite(z) & (rng.random(z.shape) < 0.95)
    labels = np.where(mask, (np.arange(w)[None, :] // 23 + 3 * (np.arange(h)[:, None] // 29)),
                      -1).astype(np.int64)
    labels[rng.random(z.shape) < 0.1] = -1
    ids = np.arange(h * w).reshape(h, w)
    flat = points.reshape(-1, 3)
    want = set()
    for a, b in (((slice(None), slice(None, -1)), (slice(None), slice(1, None))),
                 ((slice(None, -1), slice(None)), (slice(1, None), slice(None)))):
        pair = mask[a] & mask[b]
        ia, ib = ids[a][pair], ids[b][pair]
        d = flat[ib] - flat[ia]
        with np.errstate(invalid="ignore"):
            close = np.sqrt(np.einsum("ij,ij->i", d, d)) <= 0.01
        want |= set(zip(ia[close].tolist(), ib[close].tolist(), strict=True))
    got = set(zip(*(e.tolist() for e in _close_neighbours(points, mask, 0.01)), strict=True))
    assert got == want and len(got) > 1000
    want = set()
    for a, b in (((slice(None), slice(None, -1)), (slice(None), slice(1, None))),
                 ((slice(None, -1), slice(None)), (slice(1, None), slice(None))),
                 ((slice(None, -1), slice(None, -1)), (slice(1, None), slice(1, None))),
                 ((slice(None, -1), slice(1, None)), (slice(1, None), slice(None, -1)))):
        la, lb = labels[a], labels[b]
        sel = (la >= 0) & (lb >= 0) & (la != lb)
        d = points[b][sel] - points[a][sel]
        close = np.sqrt(np.einsum("ij,ij->i", d, d)) <= 0.02
        want |= set(zip(la[sel][close].tolist(), lb[sel][close].tolist(), strict=True))
    got = set(zip(*(e.tolist() for e in _touching_instances(points, labels, 0.02)),
                  strict=True))
    assert got == want and len(got) > 5
