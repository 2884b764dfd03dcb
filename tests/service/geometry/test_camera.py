"""Camera model: intrinsics validation, back-projection with skew, projection."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service import schemas
from service.errors import InvalidFieldError
from service.geometry.camera import CameraIntrinsics, backproject, pixel_rays, project

INTR = CameraIntrinsics(fx=600.0, fy=610.0, cx=319.5, cy=239.5, width=640, height=480, skew=2.0)


@st.composite
def intrinsics_and_depth(draw: st.DrawFn) -> tuple[CameraIntrinsics, np.ndarray]:
    width = draw(st.integers(4, 40))
    height = draw(st.integers(4, 40))
    fx = draw(st.floats(50.0, 2000.0))
    intr = CameraIntrinsics(
        fx=fx,
        fy=draw(st.floats(50.0, 2000.0)),
        cx=draw(st.floats(0.0, width - 1.0)),
        cy=draw(st.floats(0.0, height - 1.0)),
        width=width,
        height=height,
        skew=draw(st.floats(-0.1, 0.1)) * fx,
    )
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.1, 5.0, size=(height, width)).astype(np.float32)
    holes = rng.random((height, width)) < 0.2
    bad = np.array([0.0, np.nan, np.inf, -np.inf], dtype=np.float32)
    depth[holes] = rng.choice(bad, holes.sum())
    return intr, depth


@settings(max_examples=60, deadline=None)
@given(intrinsics_and_depth())
def test_project_after_backproject_is_identity(case: tuple[CameraIntrinsics, np.ndarray]) -> None:
    intr, depth = case
    points, pixels = backproject(depth, intr)
    np.testing.assert_allclose(project(points, intr), pixels, atol=2e-3)
    rows, cols = pixels[:, 1].astype(int), pixels[:, 0].astype(int)
    np.testing.assert_allclose(points[:, 2], depth[rows, cols], rtol=1e-6)


@settings(max_examples=60, deadline=None)
@given(intrinsics_and_depth())
def test_backproject_skips_every_invalid_reading(case: tuple[CameraIntrinsics, np.ndarray]) -> None:
    intr, depth = case
    points, pixels = backproject(depth, intr)
    expected = int((np.isfinite(depth) & (depth > 0)).sum())
    assert points.shape == (expected, 3) and pixels.shape == (expected, 2)
    assert points.dtype == np.float32 and pixels.dtype == np.float32
    assert np.all(np.isfinite(points))


def test_backproject_follows_the_skew_formula_of_the_contract() -> None:
    depth = np.zeros((480, 640), np.float32)
    u, v, z = 100, 400, 1.5
    depth[v, u] = z
    points, pixels = backproject(depth, INTR)
    y = (v - INTR.cy) / INTR.fy * z
    x = (u - INTR.cx - INTR.skew * (v - INTR.cy) / INTR.fy) / INTR.fx * z
    np.testing.assert_allclose(points[0], [x, y, z], rtol=1e-6)
    np.testing.assert_array_equal(pixels[0], [u, v])


def test_project_matches_the_camera_matrix() -> None:
    p = np.array([[0.1, -0.2, 0.9], [0.0, 0.0, 2.0]])
    uvw = (INTR.K @ p.T).T
    np.testing.assert_allclose(project(p, INTR), uvw[:, :2] / uvw[:, 2:], rtol=1e-12)


def test_points_behind_the_camera_project_to_nan() -> None:
    assert np.all(np.isnan(project(np.array([[0.0, 0.0, -1.0]]), INTR)))


def test_pixel_rays_are_cached_and_read_only() -> None:
    rays = pixel_rays(INTR)
    assert rays.shape == (480, 640, 3) and rays.dtype == np.float32
    assert pixel_rays(INTR) is rays
    assert not rays.flags.writeable
    np.testing.assert_array_equal(rays[..., 2], 1.0)


def test_backproject_honours_a_pixel_mask() -> None:
    depth = np.ones((480, 640), np.float32)
    mask = np.zeros((480, 640), bool)
    mask[10:20, 30:35] = True
    points, pixels = backproject(depth, INTR, mask=mask)
    assert len(points) == 50
    assert pixels[:, 0].min() == 30 and pixels[:, 1].max() == 19


@pytest.mark.parametrize(
    ("shape", "field"), [((480, 641), "intrinsics.width"), ((479, 640), "intrinsics.height")]
)
def test_backproject_rejects_depth_that_disagrees_with_the_intrinsics(
    shape: tuple[int, int], field: str
) -> None:
    with pytest.raises(InvalidFieldError) as info:
        backproject(np.ones(shape, np.float32), INTR)
    assert info.value.field == field


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"fx": 0.0}, "intrinsics.fx"),
        ({"fy": -5.0}, "intrinsics.fy"),
        ({"fx": float("nan")}, "intrinsics.fx"),
        ({"cx": 1e7}, "intrinsics.cx"),
        ({"cy": float("inf")}, "intrinsics.cy"),
        ({"width": 0}, "intrinsics.width"),
        ({"height": 100000}, "intrinsics.height"),
        ({"skew": 5000.0}, "intrinsics.skew"),
    ],
)
def test_absurd_intrinsics_are_rejected_naming_the_field(kwargs: dict, field: str) -> None:
    base = {"fx": 600.0, "fy": 600.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480}
    with pytest.raises(InvalidFieldError) as info:
        CameraIntrinsics(**{**base, **kwargs})
    assert info.value.field == field


def test_from_schema_and_matrix_round_trip() -> None:
    wire = schemas.Intrinsics(fx=600, fy=610, cx=319.5, cy=239.5, width=640, height=480, skew=2)
    intr = CameraIntrinsics.from_schema(wire)
    assert intr == INTR
    assert CameraIntrinsics.from_matrix(intr.K, 640, 480) == intr


def test_a_mask_of_the_wrong_size_names_the_mask() -> None:
    with pytest.raises(InvalidFieldError) as info:
        backproject(np.ones((480, 640), np.float32), INTR, mask=np.ones((10, 10), bool))
    assert info.value.field == "mask"


@pytest.mark.parametrize("stride", [1, 2, 3])
def test_strided_backprojection_is_the_strided_mask_of_the_full_one(stride: int) -> None:
    rng = np.random.default_rng(stride)
    depth = rng.uniform(0.3, 2.0, (INTR.height, INTR.width)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = 0.0
    depth[5, 7] = np.nan
    mask = rng.random(depth.shape) < 0.7
    full_mask = np.zeros_like(mask)
    full_mask[::stride, ::stride] = mask[::stride, ::stride]
    want_points, want_uv = backproject(depth, INTR, mask=full_mask)
    points, uv = backproject(depth, INTR, mask=mask, stride=stride)
    np.testing.assert_array_equal(uv, want_uv)
    np.testing.assert_array_equal(points, want_points)
