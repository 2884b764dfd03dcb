"""Dominant-plane RANSAC."""

from __future__ import annotations

import numpy as np

from service.geometry.plane import dominant_plane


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
