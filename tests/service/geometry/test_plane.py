"""Dominant-plane RANSAC."""

from __future__ import annotations

import numpy as np
import pytest

from service.geometry.plane import dominant_plane, find_support


def test_dominant_plane_finds_the_table_under_clutter() -> None:
    rng = np.random.default_rng(0)
    normal = np.array([0.1, -0.2, 1.0])
    normal /= np.linalg.norm(normal)
    a = np.cross(normal, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    st = rng.uniform(-0.3, 0.3, size=(3000, 2))
    table = st[:, :1] * a + st[:, 1:] * b + 0.7 * normal + rng.normal(0, 0.001, (3000, 1)) * normal
    clutter = rng.uniform(-0.3, 0.3, size=(1500, 3)) + 0.8 * normal
    points = np.concatenate([table, clutter])
    plane = dominant_plane(points, 0.005, np.random.default_rng(1))
    assert plane is not None
    assert abs(abs(plane.normal @ normal) - 1) < 1e-3
    assert plane.inliers[:3000].mean() > 0.97
    assert plane.inliers[3000:].mean() < 0.05
    np.testing.assert_allclose(np.abs(plane.signed_distance(table)).max(), 0.005, atol=0.003)


def test_no_plane_in_a_scatter_or_in_too_few_points() -> None:
    rng = np.random.default_rng(2)
    assert dominant_plane(rng.uniform(size=(2000, 3)), 0.002, rng) is None
    assert dominant_plane(np.zeros((2, 3)), 0.01, rng) is None


def _table_with_raised_top(top_fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Camera-frame points: a table 0.6 m below the camera (z_cam = 0.6), and a box top
    5 cm above it (z_cam = 0.55) holding ``top_fraction`` of the points."""
    num = 4000
    top = int(num * top_fraction)
    table = np.column_stack([rng.uniform(-0.3, 0.3, num - top), rng.uniform(-0.2, 0.2, num - top),
                             np.full(num - top, 0.6)])
    box = np.column_stack([rng.uniform(-0.1, 0.1, top), rng.uniform(-0.1, 0.1, top),
                           np.full(top, 0.55)])
    return np.concatenate([table, box])


def test_find_support_takes_the_table_and_orients_it_toward_the_camera() -> None:
    points = _table_with_raised_top(0.2, np.random.default_rng(0))
    plane = find_support(points, None, 0.005, np.random.default_rng(1))
    assert plane is not None
    np.testing.assert_allclose(plane.normal, [0.0, 0.0, -1.0], atol=1e-6)
    assert plane.signed_distance(np.zeros((1, 3)))[0] > 0  # camera on the normal's side
    assert plane.signed_distance(np.array([[0.0, 0.0, 0.55]]))[0] == pytest.approx(0.05)


def test_find_support_refuses_a_box_top_with_the_table_below_it() -> None:
    points = _table_with_raised_top(0.6, np.random.default_rng(0))  # the top dominates
    assert find_support(points, None, 0.005, np.random.default_rng(1)) is None


def test_find_support_refuses_a_plane_too_tilted_from_up() -> None:
    points = _table_with_raised_top(0.2, np.random.default_rng(0))
    sideways = np.array([1.0, 0.0, 0.0])
    assert find_support(points, sideways, 0.005, np.random.default_rng(1)) is None
    up = np.array([0.0, 0.0, -1.0])
    assert find_support(points, up, 0.005, np.random.default_rng(1)) is not None


def test_the_least_squares_plane_is_the_last_singular_vector_facing_the_origin() -> None:
    from service.geometry.plane import fit_plane_lstsq

    rng = np.random.default_rng(5)
    xy = rng.uniform(-0.3, 0.3, (500, 2))
    points = np.column_stack([xy, 0.7 + 0.2 * xy[:, 0] + rng.normal(0, 0.001, 500)])
    normal, offset = fit_plane_lstsq(points)
    centred = points - points.mean(axis=0)
    want = np.linalg.svd(centred, full_matrices=False)[2][2]
    assert abs(abs(float(normal @ want)) - 1.0) < 1e-9
    assert offset > 0 and abs(np.linalg.norm(normal) - 1.0) < 1e-12
    np.testing.assert_allclose(points @ normal + offset, 0.0, atol=0.005)
