"""The object-context features: offsets at the estimated centre of mass, rotation
equivariance, zeros off objects, the same features in the camera and the base frame."""

from __future__ import annotations

import numpy as np
import pytest

from model_export.nets.pointnet2 import CONTEXT_CHANNELS as NET_CHANNELS
from service.geometry.camera import CameraIntrinsics
from service.geometry.preprocess import PreprocessParams, preprocess
from service.geometry.synthetic import box_and_cylinder_scene, look_at, render_depth
from service.policies.learned import rotation_taking
from service.scene import build_scene
from service.scene.context import (
    CONTEXT_CHANNELS,
    CONTEXT_NAMES,
    object_context,
    rotate_context,
)

INTRINSICS = CameraIntrinsics(fx=600.0, fy=600.0, cx=319.5, cy=239.5, width=640, height=480)
EYE_M = (0.05, -0.35, 0.6)


@pytest.fixture(scope="module")
def frame():
    T_base_cam = look_at(np.array(EYE_M), np.zeros(3))
    depth_m = render_depth(box_and_cylinder_scene(), INTRINSICS, T_base_cam)
    params = PreprocessParams(voxel_size_m=0.006, normal_method="view")
    cloud = preprocess(depth_m, INTRINSICS, T_base_cam, params)
    return cloud, build_scene(cloud), depth_m, T_base_cam, params


def test_channel_layout_is_the_networks():
    assert CONTEXT_CHANNELS == NET_CHANNELS == len(CONTEXT_NAMES) == 8


def test_offsets_point_at_the_instance_centre_of_mass(frame):
    cloud, scene, *_ = frame
    assert len(scene.instances) >= 2
    rows = np.arange(len(cloud))
    R = cloud.T_base_cam[:3, :3]
    context = object_context(cloud.points_cam_m, rows, scene, R)
    assert context.shape == (len(cloud), CONTEXT_CHANNELS) and context.dtype == np.float32
    for instance in scene.instances:
        on = scene.instance_labels == instance.id
        assert on.any()
        # point + offset = the instance's estimated centre of mass, in the base frame.
        np.testing.assert_allclose(cloud.points_base_m[on] + context[on, 0:3],
                                   np.broadcast_to(instance.com_base_m, (on.sum(), 3)),
                                   atol=1e-5)
        footprint = np.sort(instance.extent_m[:2])[::-1]
        np.testing.assert_allclose(context[on, 4:6], np.broadcast_to(footprint, (on.sum(), 2)),
                                   atol=1e-6)
        np.testing.assert_allclose(context[on, 6], instance.extent_m[2], atol=1e-6)
        np.testing.assert_array_equal(context[on, 7], 1.0)
        np.testing.assert_allclose(context[on, 3], scene.height_m[on], atol=1e-6)
        # Points on an object stand above the support; the centre lies below its top.
        assert np.all(context[on, 3] > 0)
        assert np.all(context[on, 0:3] @ np.array([0.0, 0.0, 1.0]) < 0.5 * instance.extent_m[2]
                      + 1e-6)


def test_zeros_off_objects(frame):
    cloud, scene, *_ = frame
    off = scene.instance_labels < 0
    assert off.any()
    context = object_context(cloud.points_cam_m, np.flatnonzero(off), scene,
                             cloud.T_base_cam[:3, :3])
    np.testing.assert_array_equal(context, 0.0)


def test_repeated_rows_get_the_same_features(frame):
    cloud, scene, *_ = frame
    rows = np.array([3, 3, 10, 3])
    context = object_context(cloud.points_cam_m, rows, scene, cloud.T_base_cam[:3, :3])
    np.testing.assert_array_equal(context[0], context[1])
    np.testing.assert_array_equal(context[0], context[3])


def test_rotation_of_the_network_frame_rotates_only_the_offsets(frame):
    cloud, scene, *_ = frame
    rows = np.flatnonzero(scene.instance_labels >= 0)
    R = cloud.T_base_cam[:3, :3]
    angle = 1.1
    Rz = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0],
                   [0.0, 0.0, 1.0]])
    base = object_context(cloud.points_cam_m, rows, scene, R)
    turned = object_context(cloud.points_cam_m, rows, scene, Rz @ R)
    np.testing.assert_allclose(turned, rotate_context(base, Rz), atol=1e-5)
    np.testing.assert_allclose(turned[:, 3:], base[:, 3:], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(turned[:, :3], axis=1),
                               np.linalg.norm(base[:, :3], axis=1), atol=1e-5)


def test_camera_frame_request_gets_the_base_frame_context(frame):
    """Without extrinsics the learned policy's up-alignment frame differs from the base
    frame by a turn about up (and the plane fit's tilt): the invariant channels agree."""
    _, _, depth_m, T_base_cam, params = frame
    in_camera = preprocess(depth_m, INTRINSICS, np.eye(4), params)
    scene = build_scene(in_camera)
    R = rotation_taking(scene.up_cam, np.array([0.0, 0.0, 1.0]))
    rows = np.flatnonzero(scene.instance_labels >= 0)
    context = object_context(in_camera.points_cam_m, rows, scene, R)
    # The offsets' vertical part is measured along up in either frame.
    base_scene = build_scene(preprocess(depth_m, INTRINSICS, T_base_cam, params))
    base = object_context(in_camera.points_cam_m, rows, base_scene, T_base_cam[:3, :3])
    same = (base[:, 7] == 1) & (context[:, 7] == 1)
    assert same.mean() > 0.9
    np.testing.assert_allclose(context[same, 2], base[same, 2], atol=0.01)
    np.testing.assert_allclose(context[same, 3], base[same, 3], atol=0.01)


def test_the_context_needs_only_the_centres_not_the_whole_per_instance_part(frame):
    cloud, *_ = frame
    scene = build_scene(cloud)
    rows = np.arange(len(cloud))
    context = object_context(cloud.points_cam_m, rows, scene, cloud.T_base_cam[:3, :3])
    # The centres were built, the rest (instances' rows, borders, holes, surfaces) not
    # yet: a policy can build it while its network runs.
    assert "centres" in scene.__dict__ and "_objects" not in scene.__dict__
    assert len(scene.centres.com_cam_m) == len(scene.instances) >= 2
    for instance in scene.instances:
        np.testing.assert_array_equal(scene.centres.com_cam_m[instance.id], instance.com_cam_m)
        np.testing.assert_array_equal(scene.centres.com_base_m[instance.id],
                                      instance.com_base_m)
        np.testing.assert_array_equal(scene.centres.extent_m[instance.id], instance.extent_m)
    completed = build_scene(cloud).complete()
    np.testing.assert_array_equal(
        object_context(cloud.points_cam_m, rows, completed, cloud.T_base_cam[:3, :3]), context)
