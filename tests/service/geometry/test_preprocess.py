"""The shared preprocessing pipeline."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.errors import InvalidFieldError
from service.geometry.camera import CameraIntrinsics
from service.geometry.preprocess import PreprocessParams, preprocess, sample_network_input
from service.geometry.synthetic import (
    box_and_cylinder_scene,
    look_at,
    random_rigid_transform,
    render_depth,
)

INTR = CameraIntrinsics(fx=160.0, fy=160.0, cx=79.5, cy=59.5, width=160, height=120)
T_SCENE = look_at([0.05, -0.35, 0.65], [0.02, 0.02, 0.0])
DEPTH = render_depth(box_and_cylinder_scene(), INTR, T_SCENE)
PARAMS = PreprocessParams(voxel_size_m=0.006)


def random_rigid(seed: int) -> np.ndarray:
    return random_rigid_transform(np.random.default_rng(seed))


def test_identity_extrinsics_give_a_camera_frame_cloud() -> None:
    timings: dict[str, float] = {}
    cloud = preprocess(DEPTH, INTR, np.eye(4), PARAMS, timings=timings)
    assert cloud.frame == "camera"
    assert set(timings) == {"backproject", "preprocess", "normals"}
    n = len(cloud)
    assert n > 100
    for arr in (cloud.points_cam_m, cloud.points_base_m, cloud.normals_cam, cloud.normals_base):
        assert arr.shape == (n, 3) and arr.dtype == np.float32
    assert cloud.pixels_uv.shape == (n, 2)
    np.testing.assert_array_equal(cloud.points_cam_m, cloud.points_base_m)
    # normals face the camera
    assert np.all(np.sum(cloud.normals_cam * cloud.points_cam_m, axis=1) <= 1e-6)
    # every point is the back-projection of its pixel
    u, v = cloud.pixels_uv[:, 0].astype(int), cloud.pixels_uv[:, 1].astype(int)
    np.testing.assert_allclose(cloud.points_cam_m[:, 2], DEPTH[v, u], rtol=1e-6)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_results_with_extrinsics_equal_the_transformed_camera_frame_results(seed: int) -> None:
    T = random_rigid(seed)
    cam = preprocess(DEPTH, INTR, np.eye(4), PARAMS)
    base = preprocess(DEPTH, INTR, T, PARAMS)
    assert base.frame == "base"
    np.testing.assert_array_equal(base.points_cam_m, cam.points_cam_m)
    np.testing.assert_array_equal(base.pixels_uv, cam.pixels_uv)
    expected = cam.points_cam_m.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(base.points_base_m, expected, atol=1e-5)
    np.testing.assert_allclose(base.normals_base, cam.normals_cam @ T[:3, :3].T, atol=1e-5)


def test_workspace_mask_and_depth_range_restrict_the_points() -> None:
    full = preprocess(DEPTH, INTR, T_SCENE, PARAMS)
    lo, hi = np.array([-0.1, -0.075, 0.095]), np.array([0.1, 0.075, 0.2])
    top = preprocess(DEPTH, INTR, T_SCENE, PARAMS, workspace=(lo, hi))
    assert 0 < len(top) < len(full)
    assert np.all(top.points_base_m >= lo - 1e-6) and np.all(top.points_base_m <= hi + 1e-6)
    mask = np.zeros(DEPTH.shape, bool)
    mask[:, :40] = True
    left = preprocess(DEPTH, INTR, T_SCENE, PARAMS, mask=mask)
    assert len(left) > 0 and np.all(left.pixels_uv[:, 0] < 40)
    near = preprocess(DEPTH, INTR, T_SCENE, PARAMS, depth_range=(0.1, 0.7))
    assert 0 < len(near) < len(full) and np.all(near.points_cam_m[:, 2] <= 0.7)


def test_all_invalid_depth_gives_an_empty_cloud() -> None:
    cloud = preprocess(np.full(DEPTH.shape, np.nan, np.float32), INTR, T_SCENE, PARAMS)
    assert len(cloud) == 0 and cloud.normals_base.shape == (0, 3)
    assert cloud.num_valid_pixels == 0
    assert sample_network_input(cloud, 16, np.random.default_rng(0)).shape == (0,)


def test_preprocess_rejects_bad_inputs_naming_the_field() -> None:
    with pytest.raises(InvalidFieldError) as info:
        preprocess(DEPTH[:, :-1], INTR, np.eye(4), PARAMS)
    assert info.value.field == "intrinsics.width"
    T = np.eye(4)
    T[0, 0] = -1
    with pytest.raises(InvalidFieldError, match="reflection") as info:
        preprocess(DEPTH, INTR, T, PARAMS)
    assert info.value.field == "camera_to_base"


def test_params_round_trip_through_a_dict_and_reject_unknown_keys() -> None:
    params = PreprocessParams(voxel_size_m=0.004, depth_range_m=(0.2, 1.5), num_points=1024)
    data = params.to_dict()
    assert data["depth_range_m"] == [0.2, 1.5]
    assert PreprocessParams.from_dict(data) == params
    with pytest.raises(ValueError, match="unknown"):
        PreprocessParams.from_dict({**data, "voxel_size": 0.01})


def test_network_input_is_in_fps_order_and_padded() -> None:
    cloud = preprocess(DEPTH, INTR, T_SCENE, PARAMS)
    idx = sample_network_input(cloud, 64, np.random.default_rng(3))
    assert idx.shape == (64,) and len(set(idx.tolist())) == 64
    again = sample_network_input(cloud, 32, np.random.default_rng(3))
    np.testing.assert_array_equal(idx[:32], again)
    small = cloud.select(np.arange(10))
    padded = sample_network_input(small, 25, np.random.default_rng(0))
    assert padded.shape == (25,) and set(padded.tolist()) == set(range(10))


def test_support_removal_keeps_only_points_above_the_table() -> None:
    params = PreprocessParams(voxel_size_m=0.006, support_removal_m=0.006)
    whole = preprocess(DEPTH, INTR, T_SCENE, PARAMS)
    cloud = preprocess(DEPTH, INTR, T_SCENE, params)
    assert 0 < len(cloud) < len(whole)
    # The table is z = 0 in the base frame: nothing within 6 mm of it is left, and every
    # point of the box and the can (well above it) is kept.
    assert cloud.points_base_m[:, 2].min() > 0.006 - 1e-3
    assert np.sum(cloud.points_base_m[:, 2] > 0.01) == np.sum(whole.points_base_m[:, 2] > 0.01)
    up_cam = T_SCENE[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    assert cloud.support_normal_cam is not None
    assert float(cloud.support_normal_cam @ up_cam) > 0.999
    assert whole.support_normal_cam is None


def test_support_removal_works_without_extrinsics_and_is_deterministic() -> None:
    params = PreprocessParams(voxel_size_m=0.006, support_removal_m=0.006)
    in_base = preprocess(DEPTH, INTR, T_SCENE, params)
    in_cam = preprocess(DEPTH, INTR, np.eye(4), params)
    again = preprocess(DEPTH, INTR, np.eye(4), params)
    np.testing.assert_array_equal(in_cam.points_cam_m, again.points_cam_m)
    np.testing.assert_array_equal(in_cam.pixels_uv, in_base.pixels_uv)


def test_support_removal_finds_the_table_in_the_whole_view_not_in_the_roi() -> None:
    # A mask around the tops only: inside it the top face is the dominant plane with
    # nothing below it, but the support is looked for before the mask applies, so the
    # tops stay and only the table goes.
    params = PreprocessParams(voxel_size_m=0.006, support_removal_m=0.006)
    depth = DEPTH
    tops = np.isfinite(depth) & (depth < np.nanmin(depth) + 0.02)
    cloud = preprocess(DEPTH, INTR, T_SCENE, params, mask=tops)
    assert len(cloud) > 0 and cloud.support_normal_cam is not None
    assert cloud.points_base_m[:, 2].min() > 0.05
    uv = cloud.pixels_uv.astype(int)
    assert tops[uv[:, 1], uv[:, 0]].all()
    # The same points as the unmasked cloud's inside the mask.
    whole = preprocess(DEPTH, INTR, T_SCENE, params)
    uv_whole = whole.pixels_uv.astype(int)
    np.testing.assert_array_equal(cloud.points_cam_m,
                                  whole.points_cam_m[tops[uv_whole[:, 1], uv_whole[:, 0]]])


def test_support_removal_keeps_a_view_of_one_flat_face_whole() -> None:
    # A workspace box around the box top alone: that face is the only plane and nothing
    # lies above it, so nothing is removed.
    params = PreprocessParams(voxel_size_m=0.006, support_removal_m=0.006)
    box_top = (np.array([-0.09, -0.07, 0.09]), np.array([0.09, 0.07, 0.11]))
    cloud = preprocess(DEPTH, INTR, T_SCENE, params, workspace=box_top)
    whole = preprocess(DEPTH, INTR, T_SCENE, PARAMS, workspace=box_top)
    assert len(cloud) == len(whole) > 0
    assert cloud.support_normal_cam is None


def test_a_depth_range_beyond_float32_is_clipped_not_an_overflow() -> None:
    from service.geometry.cloud import depth_range_mask

    depth = np.array([[0.5, 2.0], [np.nan, 0.0]], dtype=np.float32)
    mask = depth_range_mask(depth, 50.0, 3.976e165)
    assert not mask.any()
    np.testing.assert_array_equal(depth_range_mask(depth, 0.1, 1e300),
                                  [[True, True], [False, False]])
