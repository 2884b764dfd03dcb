"""Normal estimation, oriented toward the camera."""

from __future__ import annotations

import numpy as np

from service.geometry.normals import (
    depth_image_normals,
    estimate_normals,
    plane_fit_normals,
    smallest_eigenvectors,
)


def tilted_plane(normal: np.ndarray, centre: np.ndarray, n: int = 30, spacing: float = 0.003):
    normal = normal / np.linalg.norm(normal)
    a = np.cross(normal, [1.0, 0, 0])
    if np.linalg.norm(a) < 1e-6:
        a = np.cross(normal, [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    g = (np.arange(n) - n / 2) * spacing
    s, t = np.meshgrid(g, g)
    return (centre + s.reshape(-1, 1) * a + t.reshape(-1, 1) * b).astype(np.float32), normal


def test_open3d_normals_of_a_plane_point_toward_the_camera() -> None:
    centre = np.array([0.1, -0.05, 0.8])
    # Normal given pointing away from the camera: the estimate must flip it.
    points, normal = tilted_plane(np.array([0.2, 0.1, 1.0]), centre)
    normals = estimate_normals(points, radius_m=0.01, max_nn=30)
    assert normals.dtype == np.float32 and normals.shape == points.shape
    np.testing.assert_allclose(normals, np.broadcast_to(-normal, normals.shape), atol=1e-4)


def test_plane_fit_normals_match_open3d_on_a_sphere() -> None:
    rng = np.random.default_rng(0)
    d = rng.normal(size=(4000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 2] < -0.3]  # the cap facing a camera at the origin
    centre = np.array([0.0, 0.0, 0.6])
    points = (centre + 0.05 * d).astype(np.float32)
    query = points[:20]
    fitted, counts = plane_fit_normals(points, query, radius_m=0.01, max_nn=30)
    assert np.all(counts >= 3)
    cos = np.sum(fitted * d[:20], axis=1)
    assert np.all(cos > 0.99)
    full = estimate_normals(points, radius_m=0.01, max_nn=30)
    assert np.all(np.sum(full[:20] * d[:20], axis=1) > 0.99)


def test_plane_fit_without_neighbours_falls_back_to_the_view_direction() -> None:
    points = np.array([[0.0, 0.0, 1.0]], np.float32)
    normals, counts = plane_fit_normals(points, np.array([[0.5, 0.0, 1.0]]), 0.01, 10)
    assert counts[0] == 0
    np.testing.assert_allclose(normals[0], -np.array([0.5, 0, 1]) / np.sqrt(1.25), rtol=1e-5)


def test_depth_image_normals_face_the_camera_and_fail_at_depth_jumps() -> None:
    from service.geometry.camera import CameraIntrinsics, pixel_rays

    intr = CameraIntrinsics(fx=300.0, fy=300.0, cx=79.5, cy=59.5, width=160, height=120)
    depth = np.full((120, 160), 0.5, np.float32)
    depth[:, 100:] = 0.6  # a step: another surface 10 cm behind
    pixels = np.array([[40.0, 60.0], [130.0, 60.0], [99.0, 60.0], [101.0, 60.0]])
    normals, valid = depth_image_normals(depth, pixel_rays(intr), pixels, 3, 0.01)
    assert valid.tolist() == [True, True, False, False]
    np.testing.assert_allclose(normals[:2], [[0, 0, -1], [0, 0, -1]], atol=1e-6)


def test_smallest_eigenvectors_match_lapack_including_repeated_eigenvalues() -> None:
    rng = np.random.default_rng(4)
    x = rng.normal(size=(2000, 3, 3))
    cov = x @ x.transpose(0, 2, 1)
    # Plane-fit covariances: two large eigenvalues and a small one, at the scales of a
    # cup's footprint (variances near (1 cm)^2, noise near (1 mm)^2).
    basis = np.linalg.qr(rng.normal(size=(500, 3, 3)))[0]
    scales = np.stack([rng.uniform(1e-5, 1e-4, 500), rng.uniform(1e-5, 1e-4, 500),
                       rng.uniform(1e-8, 1e-6, 500)], axis=1)
    planes = basis @ (scales[:, :, None] * basis.transpose(0, 2, 1))
    # Repeated and zero eigenvalues: the closed form's ill-conditioned cases.
    special = np.stack([np.eye(3), np.diag([1.0, 1.0, 2.0]), np.diag([3.0, 1.0, 1.0]),
                        np.zeros((3, 3)), np.diag([0.0, 0.0, 1.0])])
    matrices = np.concatenate([cov, planes, special])
    got = smallest_eigenvectors(matrices)
    values, vectors = np.linalg.eigh(matrices)
    assert np.allclose(np.linalg.norm(got, axis=1), 1.0)
    residual = np.linalg.norm(np.einsum("nij,nj->ni", matrices, got) - values[:, :1] * got,
                              axis=1)
    assert residual.max() <= 1e-9 * max(1.0, float(np.abs(values).max()))
    # Where the smallest eigenvalue is simple the vector is LAPACK's up to sign.
    simple = (values[:, 1] - values[:, 0]) > 1e-6 * values[:, 2]
    assert np.allclose(np.abs(np.einsum("ni,ni->n", got[simple], vectors[simple, :, 0])), 1.0,
                       atol=1e-9)
    # The plane fits' normals are their small axis.
    assert np.allclose(np.abs(np.einsum("ni,ni->n", got[2000:2500], basis[:, :, 2])), 1.0,
                       atol=1e-6)
