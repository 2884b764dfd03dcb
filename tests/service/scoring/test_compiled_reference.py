"""The suction model's compiled loops against the array-pass formulations they replaced.

``_ring_seal`` walks the (contact, point) pairs once in a compiled loop; the reference
below is the same model as a chain of numpy passes (bins by ``maximum.at``, gaps
bridged with running maxima and minima over the ring tiled three times). Both must
give the same seal and the same gap flags, on dense and on sampled surfaces.
``DepthSurface.gather`` and verification's footprint moments walk their items likewise;
the gather's reference works on the (centre, offset) grid, the moments' on bincount
sums, and each pair must agree bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.geometry.camera import CameraIntrinsics
from service.geometry.synthetic import Box, Cylinder, Scene, look_at, render_depth
from service.scoring.suction import (
    DepthSurface,
    SuctionModelParams,
    SurfaceIndex,
    _ring_seal,
    _window_offsets,
    project,
    ring_band_m,
    seal_query_radius_m,
    seal_spacing_radius,
    squared_radius,
    suction_frames,
)

CUP_R = 0.01


def _reference_fill(heights: np.ndarray, max_gap: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    num, bins = heights.shape
    valid = np.isfinite(heights)
    tiled_valid = np.tile(valid, 3)
    tiled_h = np.tile(np.where(valid, heights, 0.0), 3)
    pos = np.arange(3 * bins)
    prev = np.maximum.accumulate(np.where(tiled_valid, pos, -1), axis=1)
    nxt = np.minimum.accumulate(np.where(tiled_valid, pos, 3 * bins)[:, ::-1], axis=1)[:, ::-1]
    p, q = prev[:, bins:2 * bins], nxt[:, bins:2 * bins]
    gap = np.where(valid, 0, q - p - 1)
    ok = valid.any(axis=1) & (gap.max(axis=1, initial=0) <= max_gap)
    rows = np.arange(num)[:, None]
    hp = tiled_h[rows, np.clip(p, 0, 3 * bins - 1)]
    hq = tiled_h[rows, np.clip(q, 0, 3 * bins - 1)]
    frac = np.where(q > p, (pos[bins:2 * bins][None, :] - p) / np.maximum(q - p, 1), 0.0)
    return np.where(valid, heights, hp + (hq - hp) * frac), ok


def _reference_ring_seal(surface, contacts, frames, r, params, spacing, stretch=None):
    num, bins = len(contacts), params.num_bins
    if spacing is None:
        band = np.full(num, params.ring_band_m)
        max_gap = np.zeros(num, dtype=np.int64)
    else:
        band = ring_band_m(spacing, 1.0 if stretch is None else stretch, params)
        max_gap = np.floor(params.spacing_gap_factor * np.asarray(spacing)
                           / (2 * math.pi * r / bins)).astype(np.int64)
    owner, points = surface.neighbourhoods(contacts, seal_query_radius_m(spacing, r, params,
                                                                         stretch))
    d = np.asarray(points, dtype=np.float64) - contacts[owner]
    zp = np.einsum("ij,ij->i", d, frames[owner, 2])
    rho = np.sqrt(np.maximum(np.einsum("ij,ij->i", d, d) - zp * zp, 0.0))
    in_window = np.abs(zp) <= params.seal_height_window * r
    intruded = np.zeros(num, dtype=bool)
    intruded[owner[in_window & (rho < r) & (zp > params.intrusion_m)]] = True
    ring = in_window & (np.abs(rho - r) < band[owner])
    axes = frames[owner[ring]]
    angle = np.arctan2(np.einsum("ij,ij->i", d[ring], axes[:, 1]),
                       np.einsum("ij,ij->i", d[ring], axes[:, 0]))
    bin_idx = np.floor((angle + math.pi) / (2 * math.pi) * bins).astype(np.int64) % bins
    flat = np.full(num * bins, -np.inf)
    np.maximum.at(flat, owner[ring] * bins + bin_idx, zp[ring])
    heights = flat.reshape(num, bins)
    heights[~np.isfinite(heights)] = np.nan
    heights, ring_ok = _reference_fill(heights, max_gap)
    chord = 2 * r * math.sin(math.pi / bins)
    dh = np.diff(np.concatenate([heights, heights[:, :1]], axis=1), axis=1)
    deform = chord / np.sqrt(chord * chord + np.max(dh * dh, axis=1))
    seal = np.exp(-params.fit_coefficient * np.var(heights, axis=1)) * deform
    return np.where(ring_ok & ~intruded, seal, 0.0), ~ring_ok & ~intruded


def _rendered_surface(dropout: float, seed: int) -> tuple[DepthSurface, np.ndarray]:
    """A depth image of a box and a can with noise and dropouts, and contacts on its
    readings (faces, edges, the table, the can's curve)."""
    intr = CameraIntrinsics(fx=600.0, fy=600.0, cx=159.5, cy=119.5, width=320, height=240)
    T = look_at([0.15, -0.2, 0.55], [0.0, 0.0, 0.0])
    scene = Scene(boxes=(Box(center_m=(0.0, 0.0, 0.04), size_m=(0.12, 0.08, 0.08)),),
                  cylinders=(Cylinder((0.09, 0.06), 0.03, 0.1),))
    rng = np.random.default_rng(seed)
    depth = render_depth(scene, intr, T)
    depth = (depth + rng.normal(0.0, 0.0007, depth.shape)).astype(np.float32)
    depth[rng.random(depth.shape) < dropout] = np.nan
    surface = DepthSurface(depth, intr)
    rows, cols = np.nonzero(np.isfinite(depth))
    pick = rng.choice(len(rows), 300, replace=False)
    z = depth[rows[pick], cols[pick]].astype(np.float64)
    contacts = np.stack([(cols[pick] - intr.cx) / intr.fx * z,
                         (rows[pick] - intr.cy) / intr.fy * z, z], axis=1)
    return surface, contacts


def _approaches(contacts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Toward the camera, tilted at random up to 40 degrees."""
    a = contacts / np.linalg.norm(contacts, axis=1, keepdims=True)
    a = a + rng.normal(0.0, 0.35, a.shape)
    return a / np.linalg.norm(a, axis=1, keepdims=True)


@pytest.mark.parametrize("dropout", [0.0, 0.3, 0.6])
def test_the_compiled_ring_pass_equals_the_array_passes_on_a_depth_image(dropout: float):
    rng = np.random.default_rng(7)
    surface, contacts = _rendered_surface(dropout, seed=int(dropout * 10))
    frames = suction_frames(_approaches(contacts, rng))
    params = SuctionModelParams()
    spacing = surface.sample_spacing_m(contacts, seal_spacing_radius(CUP_R, params))
    for stretch in (None, 1.0 + rng.random(len(contacts))):
        seal, gaps = _ring_seal(surface, contacts, frames, CUP_R, params, spacing, stretch)
        want_seal, want_gaps = _reference_ring_seal(surface, contacts, frames, CUP_R, params,
                                                    spacing, stretch)
        np.testing.assert_allclose(seal, want_seal, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(gaps, want_gaps)
    # The case mixes outcomes: sealing rings, rings with gaps, rings that fail.
    assert np.any(seal > 0.1) and np.any(seal == 0.0)
    if dropout >= 0.3:
        assert np.any(gaps)


def test_the_compiled_ring_pass_equals_the_array_passes_on_dense_points():
    """A dense point set (no spacing reported: every bin needs a point), with a step
    that intrudes and a hole in one face."""
    rng = np.random.default_rng(3)
    g = np.arange(-0.03, 0.03, 0.0004)
    x, y = np.meshgrid(g, g)
    z = np.where(x > 0.012, 0.008, 0.0) + rng.normal(0.0, 0.0002, x.shape)
    keep = ~((np.abs(x + 0.015) < 0.002) & (np.abs(y) < 0.01))
    points = np.stack([x[keep], y[keep], z[keep]], axis=1)
    surface = SurfaceIndex(points)
    contacts = np.stack([rng.uniform(-0.02, 0.02, 80), rng.uniform(-0.02, 0.02, 80),
                         np.zeros(80)], axis=1)
    approaches = np.tile([0.0, 0.0, -1.0], (80, 1)) + rng.normal(0.0, 0.1, (80, 3))
    frames = suction_frames(approaches / np.linalg.norm(approaches, axis=1, keepdims=True))
    params = SuctionModelParams()
    seal, gaps = _ring_seal(surface, contacts, frames, CUP_R, params, None)
    want_seal, want_gaps = _reference_ring_seal(surface, contacts, frames, CUP_R, params, None)
    np.testing.assert_allclose(seal, want_seal, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(gaps, want_gaps)
    assert np.any(seal > 0.5) and np.any(seal == 0.0)


def test_an_empty_query_seals_nothing():
    surface = SurfaceIndex(np.zeros((0, 3)))
    contacts = np.array([[0.0, 0.0, 0.5]])
    frames = suction_frames(np.array([[0.0, 0.0, 1.0]]))
    seal, gaps = _ring_seal(surface, contacts, frames, CUP_R, SuctionModelParams(), None)
    assert seal.tolist() == [0.0] and gaps.tolist() == [True]


def _reference_gather(surface: DepthSurface, centres: np.ndarray, radius_m):
    uv = np.rint(project(centres, surface.intrinsics) / surface.stride)
    ok = np.all(np.isfinite(uv), axis=1)
    uv = np.where(ok[:, None], uv, -(10**6)).astype(np.int64)
    z_near = np.maximum(centres[:, 2] - radius_m, 1e-3)
    half_windows = np.ceil(radius_m * surface._focal / z_near)
    stride = np.maximum(1, np.ceil(half_windows / surface.window_samples)).astype(np.int64)
    half = int(min(surface.window_samples, np.max(np.ceil(half_windows / stride))))
    offsets = _window_offsets(surface.window_samples)
    offsets = offsets[np.max(np.abs(offsets), axis=1) <= half]
    offsets = offsets[np.sum(offsets ** 2, axis=1) <= (half + 1) ** 2]
    height, width = surface.depth_m.shape
    cols = uv[:, 0:1] + offsets[None, :, 0] * stride[:, None]
    rows = uv[:, 1:2] + offsets[None, :, 1] * stride[:, None]
    inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    flat = np.where(inside, rows * width + cols, 0)
    z = np.where(inside, surface.depth_m.reshape(-1)[flat], np.nan)
    c = centres.astype(np.float32)
    x = surface._rays_x[flat] * z
    y = surface._rays_y[flat] * z
    dist_sq = (x - c[:, 0:1]) ** 2 + (y - c[:, 1:2]) ** 2 + (z - c[:, 2:3]) ** 2
    limit = squared_radius(radius_m, dist_sq.dtype)
    with np.errstate(invalid="ignore"):
        near = dist_sq <= (limit[:, None] if isinstance(limit, np.ndarray) else limit)
    owner, _ = np.nonzero(near)
    return owner, np.stack([x[near], y[near], z[near]], axis=1), dist_sq[near]


@pytest.mark.parametrize("stride", [1, 3])
def test_the_compiled_window_gather_equals_the_grid_gather(stride: int):
    """Centres inside the image, at its border and off it, behind the camera; one
    radius for all and one per centre (wide enough to stride the window)."""
    surface, contacts = _rendered_surface(0.2, seed=5)
    surface = DepthSurface(np.where(np.isfinite(surface.depth_m), surface.depth_m, 0.0),
                           surface.intrinsics, stride=stride)
    rng = np.random.default_rng(11)
    extra = np.array([[-0.2, -0.15, 0.5], [0.3, 0.0, 0.5], [0.0, 0.0, -0.4],
                      [0.0, 0.0, 0.0]])
    centres = np.concatenate([contacts[:60], extra])
    for radius in (0.012, rng.uniform(0.005, 0.06, len(centres))):
        owner, points, dist_sq = surface.gather(centres, radius)
        want = _reference_gather(surface, centres, radius)
        np.testing.assert_array_equal(owner, want[0])
        np.testing.assert_array_equal(points, want[1])
        np.testing.assert_array_equal(dist_sq, want[2])
        assert points.dtype == np.float32 and dist_sq.dtype == np.float32
        assert len(owner) > 1000


def test_the_compiled_footprint_moments_equal_the_bincount_sums():
    """Verification's footprint covariances: one compiled pass against per-coordinate
    ``bincount`` sums, bit for bit (the same sums in the same order)."""
    from service.scoring.verify import _footprint_moments

    surface, contacts = _rendered_surface(0.1, seed=2)
    owner, points = surface.neighbourhoods(contacts, 0.01)
    num = len(contacts)
    d = np.asarray(points, dtype=np.float64) - contacts[owner]
    counts = np.bincount(owner, minlength=num).astype(np.float64)
    safe = np.maximum(counts, 1.0)
    sums = np.stack([np.bincount(owner, d[:, i], minlength=num) for i in range(3)], 1)
    mean = sums / safe[:, None]
    want = np.empty((num, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            second = np.bincount(owner, d[:, i] * d[:, j], minlength=num) / safe
            want[:, i, j] = want[:, j, i] = second - mean[:, i] * mean[:, j]
    got_counts, got = _footprint_moments(owner, points, contacts)
    np.testing.assert_array_equal(got_counts, counts)
    np.testing.assert_array_equal(got, want)
    assert np.all(np.isfinite(got))


def test_the_compiled_cup_body_test_equals_the_array_passes():
    """``collision_mask`` against the cup body as array passes over the pairs, for cups
    on the box and the can, tilted at random (some graze the box's side)."""
    from service.scoring.suction import collision_mask

    rng = np.random.default_rng(9)
    surface, contacts = _rendered_surface(0.05, seed=3)
    approaches = _approaches(contacts, rng)
    params = SuctionModelParams()
    frames = suction_frames(approaches)
    near, far = params.collision_near_m, params.collision_far_m
    centres = contacts + frames[:, 2] * (near + far) / 2
    owner, points = surface.neighbourhoods(centres, math.hypot((far - near) / 2, CUP_R))
    d = np.asarray(points, dtype=np.float64) - contacts[owner]
    local = np.einsum("kij,kj->ki", frames[owner], d)
    inside = ((local[:, 2] >= near) & (local[:, 2] <= far)
              & (local[:, 0] ** 2 + local[:, 1] ** 2 < CUP_R ** 2))
    want = np.zeros(len(contacts), dtype=bool)
    want[owner[inside]] = True
    got = collision_mask(surface, contacts, approaches, CUP_R, params)
    np.testing.assert_array_equal(got, want)
    assert 0 < got.sum() < len(got)


def test_a_shared_gather_filters_pairs_like_a_mask():
    """``GatheredSurface`` answering a smaller radius: the pairs a boolean mask over its
    squared distances keeps, in order, for one radius and one per centre."""
    from service.scoring.verify import GatheredSurface

    surface, contacts = _rendered_surface(0.1, seed=4)
    gathered = GatheredSurface(surface, contacts[:50], 0.02)
    rng = np.random.default_rng(1)
    for radius in (0.011, rng.uniform(0.004, 0.02, 50)):
        owner, points = gathered.neighbourhoods(contacts[:50], radius)
        limit = squared_radius(radius, np.dtype(np.float32))
        keep = gathered._dist_sq <= (limit[gathered.owner] if isinstance(limit, np.ndarray)
                                     else limit)
        np.testing.assert_array_equal(owner, gathered.owner[keep])
        np.testing.assert_array_equal(points, gathered.points[keep])
        assert 0 < keep.sum() < len(keep)
