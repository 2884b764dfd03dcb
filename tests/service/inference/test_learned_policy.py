"""The learned policy on preprocessed clouds: FPS input, deduplicated sampler picks."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from service.geometry.camera import CameraIntrinsics
from service.geometry.preprocess import preprocess
from service.geometry.sampling import farthest_point_sampling
from service.geometry.synthetic import box_and_cylinder_scene, look_at, render_depth
from service.inference.manifest import load_bundle
from service.policies.learned import (
    MIN_ROI_POINTS,
    FastPath,
    LearnedPolicy,
    fast_fps_order,
    rotation_taking,
    unique_best,
)
from service.scene import build_scene
from service.scene.model import WARN_UP_FROM_PLANE

SMALL_POINTS = 256
#: A VGA camera 60 cm above the table, looking down at the test scene.
INTRINSICS = CameraIntrinsics(fx=600.0, fy=600.0, cx=319.5, cy=239.5, width=640, height=480)
EYE_M = (0.05, -0.35, 0.6)


@pytest.fixture(scope="module")
def policy(bundle_dir):
    return LearnedPolicy(load_bundle(bundle_dir))


@pytest.fixture(scope="module")
def scene_cloud(policy):
    T_base_cam = look_at(np.array(EYE_M), np.zeros(3))
    depth_m = render_depth(box_and_cylinder_scene(), INTRINSICS, T_base_cam)
    return preprocess(depth_m, INTRINSICS, T_base_cam, policy.preprocess_params)


def test_unique_best_keeps_highest_score_of_each_index():
    idx, scores = unique_best(np.array([4, 2, 4, 7, 2]), np.array([0.1, 0.5, 0.9, 0.5, 0.2]))
    assert idx.tolist() == [4, 2, 7]
    np.testing.assert_allclose(scores, [0.9, 0.5, 0.5])


def test_policy_reads_preprocessing_from_the_manifest(policy, bundle_dir):
    assert policy.preprocess_params.voxel_size_m == 0.006
    assert policy.preprocess_params.num_points == SMALL_POINTS
    assert policy.identity.sha256 == policy.bundle.manifest.sha256


def test_candidates_are_unique_rows_of_the_cloud_best_first(policy, scene_cloud):
    timings: dict[str, float] = {}
    result = policy.candidates(scene_cloud, timings)
    assert len(scene_cloud) > SMALL_POINTS
    assert result.num_points == SMALL_POINTS
    # The sampler's picks and every other input point, each once.
    assert policy.bundle.manifest.num_samples < result.indices.size <= SMALL_POINTS
    assert np.unique(result.indices).size == result.indices.size
    assert np.all((result.indices >= 0) & (result.indices < len(scene_cloud)))
    assert np.all(np.diff(result.scores) <= 0)
    assert np.all((result.scores >= 0) & (result.scores <= 1))
    # "scene": the scene model's per-instance part, built while the network ran.
    assert set(timings) == {"sample", "normals", "scene", "inference"}
    np.testing.assert_allclose(np.linalg.norm(result.normals_cam, axis=1), 1.0, atol=1e-5)


def test_the_scene_completed_while_the_network_runs_gives_the_same_candidates(
        policy, scene_cloud):
    # The policy builds the scene's per-instance part beside onnxruntime; a scene
    # completed beforehand must give exactly the same candidates.
    lazy = build_scene(scene_cloud)
    assert "_objects" not in vars(lazy)
    overlapped = policy.candidates(scene_cloud, scene=lazy)
    assert "_objects" in vars(lazy)
    sequential = policy.candidates(scene_cloud, scene=build_scene(scene_cloud).complete())
    np.testing.assert_array_equal(overlapped.indices, sequential.indices)
    np.testing.assert_array_equal(overlapped.scores, sequential.scores)
    np.testing.assert_array_equal(overlapped.normals_cam, sequential.normals_cam)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_a_forked_process_runs_the_network_on_threads_of_its_own(policy, scene_cloud):
    # A thread pool's threads do not survive a fork: a child reusing its parent's pool
    # would wait forever for them (the alarm ends such a child instead).
    expected = policy.candidates(scene_cloud).indices  # the parent's pool exists now
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - runs in the child
        try:
            signal.alarm(60)
            os.write(write_end, policy.candidates(scene_cloud).indices.tobytes())
        finally:
            os._exit(0)
    os.close(write_end)
    with os.fdopen(read_end, "rb") as pipe:
        got = pipe.read()
    _, status = os.waitpid(pid, 0)
    assert os.WIFEXITED(status), "the forked child did not finish"
    np.testing.assert_array_equal(np.frombuffer(got, dtype=np.int64), expected)


def _depth_and_pose():
    T_base_cam = look_at(np.array(EYE_M), np.zeros(3))
    return render_depth(box_and_cylinder_scene(), INTRINSICS, T_base_cam), T_base_cam


def test_fast_path_gives_the_network_what_the_full_pipeline_would(policy):
    """Lazy normals + bucket FPS against Open3D normals of every point, same FPS order."""
    depth_m, T_base_cam = _depth_and_pose()
    full = preprocess(depth_m, INTRINSICS, T_base_cam, policy.training_preprocess)
    fast = preprocess(depth_m, INTRINSICS, T_base_cam, policy.preprocess_params)
    assert policy.preprocess_params.normal_method == "view"
    np.testing.assert_array_equal(full.points_cam_m, fast.points_cam_m)
    scene = build_scene(fast)
    pool = np.flatnonzero(scene.instance_labels >= 0)
    rows = pool[fast_fps_order(full.points_cam_m[pool], SMALL_POINTS)]
    out = policy.bundle.session.run(full.points_base_m[rows], full.normals_base[rows])
    want_rows, want_scores = unique_best(np.r_[rows[out.sample_indices], rows],
                                         np.r_[out.sample_scores, out.point_scores])
    got = policy.candidates(fast, scene=scene)
    np.testing.assert_array_equal(np.sort(got.indices), np.sort(want_rows))
    np.testing.assert_allclose(np.sort(got.scores), np.sort(want_scores), atol=1e-4)
    angles = np.degrees(np.arccos(np.clip(
        np.sum(got.normals_cam * full.normals_cam[got.indices], axis=1), -1.0, 1.0)))
    assert angles.max() < 0.5


def test_bucket_fps_is_an_exact_farthest_point_order():
    rng = np.random.default_rng(4)
    points = (rng.uniform(size=(5000, 3)) * [0.6, 0.45, 0.1]).astype(np.float32)
    order = fast_fps_order(points, 300)
    assert np.unique(order).size == 300
    np.testing.assert_array_equal(order, farthest_point_sampling(points, 300, int(order[0])))


def test_plain_pipeline_still_serves(bundle_dir, scene_cloud):
    plain = LearnedPolicy(load_bundle(bundle_dir), FastPath(lazy_normals=False, bucket_fps=False))
    assert plain.preprocess_params == plain.training_preprocess
    depth_m, T_base_cam = _depth_and_pose()
    cloud = preprocess(depth_m, INTRINSICS, T_base_cam, plain.preprocess_params)
    result = plain.candidates(cloud)
    assert result.indices.size > 0
    np.testing.assert_allclose(result.normals_cam, cloud.normals_cam[result.indices])


def test_same_frame_gives_the_same_candidates(policy, scene_cloud):
    first = policy.candidates(scene_cloud)
    again = policy.candidates(scene_cloud)
    np.testing.assert_array_equal(first.indices, again.indices)


def test_small_cloud_is_padded_and_picks_stay_unique(policy, scene_cloud):
    small = scene_cloud.select(np.arange(40))
    result = policy.candidates(small)
    assert result.num_points == 40
    assert np.unique(result.indices).size == result.indices.size
    assert np.all(result.indices < 40)


def test_empty_cloud_gives_no_candidates(policy, scene_cloud):
    result = policy.candidates(scene_cloud.select(np.zeros(len(scene_cloud), dtype=bool)))
    assert result.indices.size == 0 and result.num_points == 0


def test_rotation_taking_maps_a_to_b():
    rng = np.random.default_rng(1)
    for _ in range(20):
        a, b = rng.normal(size=3), rng.normal(size=3)
        R = rotation_taking(a, b)
        np.testing.assert_allclose(R @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-9)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(rotation_taking(np.array([0, 0, 1.0]), np.array([0, 0, -1.0]))
                               @ np.array([0, 0, 1.0]), [0, 0, -1.0], atol=1e-12)


def test_camera_frame_cloud_is_turned_upright_before_the_network(policy, bundle_dir):
    """Without extrinsics, the network sees the same upright cloud as with them."""
    T_base_cam = look_at(np.array(EYE_M), np.zeros(3))
    depth_m = render_depth(box_and_cylinder_scene(), INTRINSICS, T_base_cam)
    in_camera = preprocess(depth_m, INTRINSICS, np.eye(4), policy.preprocess_params)
    in_base = preprocess(depth_m, INTRINSICS, T_base_cam, policy.preprocess_params)
    scene = build_scene(in_camera)
    true_up = T_base_cam[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    assert WARN_UP_FROM_PLANE in scene.warnings
    assert np.degrees(np.arccos(np.clip(scene.up_cam @ true_up, -1, 1))) < 2.0
    from_camera = policy.candidates(in_camera, scene=scene)
    from_base = policy.candidates(in_base)
    # The same points, up to the heading about +z (which training augments away)
    # and the plane fit's small tilt: most of the picks agree.
    shared = np.intersect1d(from_camera.indices, from_base.indices).size
    assert shared >= 0.5 * min(from_camera.indices.size, from_base.indices.size)


def test_pixel_stride_override_is_the_only_departure_from_training(bundle_dir):
    policy = LearnedPolicy(load_bundle(bundle_dir), FastPath(pixel_stride=2))
    params = policy.preprocess_params
    assert params.pixel_stride == 2 and policy.training_preprocess.pixel_stride == 1
    from dataclasses import replace

    assert replace(params, pixel_stride=1, normal_method="open3d") == policy.training_preprocess


def test_a_thing_too_broken_up_for_an_instance_still_keeps_the_input_off_the_table(policy):
    from service.geometry.synthetic import Box, Scene

    T_base_cam = look_at(np.array(EYE_M), np.zeros(3))
    box = Box(center_m=(0.0, 0.0, 0.03), size_m=(0.12, 0.10, 0.06))
    depth_m = render_depth(Scene(boxes=(box,)), INTRINSICS, T_base_cam)
    # The sensor reads one pixel in ten on the box (a dark or shiny top): its readings
    # are too scattered for any instance, but they still stand above the table.
    cloud_all = preprocess(depth_m, INTRINSICS, T_base_cam, policy.preprocess_params)
    on_box = np.zeros(depth_m.shape, bool)
    uv = cloud_all.pixels_uv[cloud_all.points_base_m[:, 2] > 0.01].astype(int)
    on_box[uv[:, 1].min():uv[:, 1].max() + 1, uv[:, 0].min():uv[:, 0].max() + 1] = True
    dropped = on_box & (np.random.default_rng(3).random(depth_m.shape) > 0.1)
    depth_m = np.where(dropped, np.nan, depth_m)
    cloud = preprocess(depth_m, INTRINSICS, T_base_cam, policy.preprocess_params)
    scene = build_scene(cloud)
    assert scene.instances == ()
    assert scene.roi.sum() >= MIN_ROI_POINTS
    result = policy.candidates(cloud, scene=scene)
    heights = cloud.points_base_m[np.asarray(result.indices), 2]
    assert len(heights) and heights.min() > 0.005, heights.min()
