"""Verification and refinement of candidates on the observed surface; the fallback
order spread across instances."""

from __future__ import annotations

import numpy as np

from service.geometry.camera import CameraIntrinsics
from service.geometry.preprocess import preprocess
from service.geometry.synthetic import Box, Scene, look_at, render_depth
from service.policies.analytic import ANALYTIC_PREPROCESS
from service.pose.ranking import spread_order
from service.scene import build_scene
from service.scoring.verify import VerifyParams, rim_on_objects, verify_candidates
from service.types import ExcludeSphere

INTR = CameraIntrinsics(fx=600.0, fy=600.0, cx=319.5, cy=239.5, width=640, height=480)
T_BASE_CAM = look_at(np.array([0.0, -0.05, 0.6]), np.zeros(3))
#: Small enough that its whole top face is within the wrench's reach of its centre.
BOX = Box(center_m=(0.0, 0.0, 0.02), size_m=(0.06, 0.06, 0.04))
TOP_Z = 0.04


def _cloud_and_scene():
    depth = render_depth(Scene(boxes=(BOX,)), INTR, T_BASE_CAM)
    cloud = preprocess(depth, INTR, T_BASE_CAM, ANALYTIC_PREPROCESS)
    return cloud, build_scene(cloud)


def test_a_candidate_at_the_edge_of_a_face_is_moved_onto_it() -> None:
    cloud, scene = _cloud_and_scene()
    top = np.abs(cloud.points_base_m[:, 2] - TOP_Z) < 0.002
    # The top-face point nearest the +x edge: the cup hangs over it there.
    edge_row = np.flatnonzero(top)[np.argmax(cloud.points_base_m[top, 0])]
    out = verify_candidates(cloud, scene, np.array([edge_row]), np.array([0.9]), None, 0.01)
    assert len(out) == 1
    moved = np.linalg.norm(out.positions_cam_m[0] - cloud.points_cam_m[edge_row])
    assert 0.005 < moved <= 0.0225
    refined_base = (T_BASE_CAM[:3, :3] @ out.positions_cam_m[0]) + T_BASE_CAM[:3, 3]
    assert refined_base[0] < cloud.points_base_m[edge_row, 0] - 0.004  # away from the edge
    assert out.seal[0] > 0.5 and out.quality[0] > 0.5


def test_a_cup_rim_over_the_edge_of_an_object_is_half_off_it() -> None:
    cloud, scene = _cloud_and_scene()
    top = np.flatnonzero(np.abs(cloud.points_base_m[:, 2] - TOP_Z) < 0.002)
    centre = top[np.argmin(np.linalg.norm(cloud.points_base_m[top, :2], axis=1))]
    edge = top[np.argmax(cloud.points_base_m[top, 0])]
    rows = np.array([centre, edge])
    up = np.tile(T_BASE_CAM[:3, :3].T @ np.array([0.0, 0.0, 1.0]), (2, 1))
    share = rim_on_objects(scene, INTR, cloud.points_cam_m[rows], up, 0.01, 16)
    assert share[0] == 1.0
    # Half the rim hangs past the box's +x face, over the table.
    assert 0.3 <= share[1] <= 0.7


def test_candidates_off_every_object_are_dropped() -> None:
    cloud, scene = _cloud_and_scene()
    table = np.flatnonzero(np.abs(cloud.points_base_m[:, 2]) < 0.002)[:5]
    top = np.flatnonzero(np.abs(cloud.points_base_m[:, 2] - TOP_Z) < 0.002)[:5]
    out = verify_candidates(cloud, scene, np.r_[table, top], np.full(10, 0.5), None, 0.01)
    assert len(out) > 0
    assert set(out.source_rows.tolist()) <= set(top.tolist())
    assert np.all(out.instance >= 0)


def test_refinement_never_enters_an_excluded_region() -> None:
    cloud, scene = _cloud_and_scene()
    top = np.flatnonzero(np.abs(cloud.points_base_m[:, 2] - TOP_Z) < 0.002)
    far = top[np.linalg.norm(cloud.points_base_m[top, :2], axis=1) > 0.02]
    sphere = ExcludeSphere(center_base_m=np.array([0.0, 0.0, TOP_Z]), radius_m=0.015)
    out = verify_candidates(cloud, scene, far[:20], np.full(min(20, len(far)), 0.5), None,
                            0.01, exclude=(sphere,))
    positions = out.positions_cam_m @ T_BASE_CAM[:3, :3].T + T_BASE_CAM[:3, 3]
    assert len(out) > 0
    assert np.all(np.linalg.norm(positions - sphere.center_base_m, axis=1) > sphere.radius_m)


def test_the_fallback_order_alternates_between_instances() -> None:
    scores = np.array([0.9, 0.85, 0.8, 0.7, 0.3])
    groups = np.array([0, 0, 0, 1, 2])
    order = spread_order(scores, np.arange(5), groups, decay=0.7)
    # 0.9 (A); A's next is 0.85 * 0.7 = 0.595 < 0.7 (B); then A's 0.595; then ...
    assert order.tolist()[:3] == [0, 3, 1]
    assert sorted(order.tolist()) == [0, 1, 2, 3, 4]
    np.testing.assert_array_equal(spread_order(scores, np.arange(5), groups, decay=1.0),
                                  np.arange(5))


def test_collisions_checked_best_first_choose_as_checking_every_try() -> None:
    from service.scoring.suction import collision_mask
    from service.scoring.verify import _best_tries

    cloud, scene = _cloud_and_scene()
    rng = np.random.default_rng(4)
    rows = rng.choice(np.flatnonzero(scene.instance_labels >= 0), 40)
    # A cluttered set of tries: 8 candidates of 5 tries, some of them near the box's
    # side (the cup body there reaches the table or the box), some scoring zero.
    contacts = cloud.points_cam_m[rows].astype(np.float64)
    normals = -contacts / np.linalg.norm(contacts, axis=1, keepdims=True)
    tilt = rng.normal(0.0, 0.6, normals.shape)
    normals = normals + tilt
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    owner = np.repeat(np.arange(8), 5)
    free = rng.uniform(0.0, 1.0, 40) * (rng.random(40) > 0.3)
    best, hits = _best_tries(scene.obstacles, contacts, normals, owner, free, 0.01,
                             VerifyParams().suction)
    every = collision_mask(scene.obstacles, contacts, -normals, 0.01, VerifyParams().suction)
    assert every.any() and not every.all()
    quality = free * (1.0 - every)
    order = np.lexsort((np.arange(40), -quality, owner))
    first = np.r_[True, owner[order][1:] != owner[order][:-1]]
    np.testing.assert_array_equal(best, order[first])
    checked = hits > 0
    assert np.all(every[checked])  # what was found colliding does collide
    np.testing.assert_array_equal(hits[best] > 0, every[best])


def test_candidates_that_do_not_verify_are_left_out_when_another_does() -> None:
    from dataclasses import replace

    # Beside the box, an 8 mm thin fin: no cup seals on its top, within reach or not.
    fin = Box(center_m=(0.12, 0.0, 0.025), size_m=(0.008, 0.08, 0.05))
    depth = render_depth(Scene(boxes=(BOX, fin)), INTR, T_BASE_CAM)
    cloud = preprocess(depth, INTR, T_BASE_CAM, ANALYTIC_PREPROCESS)
    scene = build_scene(cloud)
    on_fin = np.abs(cloud.points_base_m[:, 0] - 0.12) < 0.004
    fin_row = np.flatnonzero(on_fin & (scene.instance_labels >= 0))[0]
    top = np.flatnonzero((np.abs(cloud.points_base_m[:, 2] - TOP_Z) < 0.002)
                         & (np.abs(cloud.points_base_m[:, 0]) < 0.03))
    box_row = top[np.argmin(np.linalg.norm(cloud.points_base_m[top, :2], axis=1))]
    rows, prior = np.array([fin_row, box_row]), np.array([0.95, 0.6])
    params = replace(VerifyParams(), centre_proposals=0)
    everything = verify_candidates(cloud, scene, rows, prior, None, 0.01,
                                   replace(params, drop_unverified=False))
    assert len(everything) == 2
    assert everything.quality[everything.source_rows == fin_row][0] == 0.0
    out = verify_candidates(cloud, scene, rows, prior, None, 0.01, params)
    assert list(out.source_rows) == [box_row] and out.quality[0] > 0.5
    # With nothing that verifies, the candidates stay (the answer warns instead).
    alone = verify_candidates(cloud, scene, np.array([fin_row]), np.array([0.95]), None,
                              0.01, params)
    assert len(alone) == 1 and alone.quality[0] == 0.0


def test_refinement_stays_on_the_thing_not_the_support_beside_it() -> None:
    # The contract on a low box, whose rim tries reach the table 1.5 cm below: refined
    # grasps stay on the box, and the support beside it is below the ROI's floor. (The
    # real tote frame in tests/service/test_real_frames.py is the case where such a try
    # won before the rule.)
    low = Box(center_m=(0.0, 0.0, 0.0075), size_m=(0.08, 0.06, 0.015))
    depth = render_depth(Scene(boxes=(low,)), INTR, T_BASE_CAM)
    cloud = preprocess(depth, INTR, T_BASE_CAM, ANALYTIC_PREPROCESS)
    scene = build_scene(cloud)
    assert scene.roi_min_height_m is not None
    top = np.flatnonzero(np.abs(cloud.points_base_m[:, 2] - 0.015) < 0.002)
    xy = cloud.points_base_m[top, :2]
    rim = top[np.maximum(np.abs(xy[:, 0]) - 0.04, np.abs(xy[:, 1]) - 0.03) > -0.004]
    out = verify_candidates(cloud, scene, rim, np.full(len(rim), 0.5), None, 0.01,
                            VerifyParams(num_verified=len(rim), drop_unverified=False))
    positions = out.positions_cam_m @ T_BASE_CAM[:3, :3].T + T_BASE_CAM[:3, 3]
    assert len(out) > 0 and np.all(positions[:, 2] > 0.01)
    assert np.all(scene.above_floor(out.positions_cam_m))
    table = cloud.points_cam_m[np.abs(cloud.points_base_m[:, 2]) < 0.002][:50]
    assert not np.any(scene.above_floor(table))


def test_where_nothing_seals_the_fallback_order_is_nearest_the_centre_of_mass() -> None:
    from dataclasses import replace

    cloud, scene = _cloud_and_scene()
    top = np.flatnonzero(np.abs(cloud.points_base_m[:, 2] - TOP_Z) < 0.002)
    off_centre = np.linalg.norm(cloud.points_base_m[top, :2], axis=1)
    centre_row, edge_row = top[np.argmin(off_centre)], top[np.argmax(off_centre)]
    # A cup wider than the 6 cm top overhangs it everywhere: nothing seals, and a prior
    # of zero (the analytic policy's own quality there) leaves only the wrench to rank.
    params = replace(VerifyParams(), centre_proposals=0)
    out = verify_candidates(cloud, scene, np.array([edge_row, centre_row]), np.zeros(2),
                            None, 0.035, params)
    assert len(out) == 2 and np.all(out.seal == 0.0)
    centre = out.scores[out.source_rows == centre_row][0]
    edge = out.scores[out.source_rows == edge_row][0]
    assert 0.0 < edge < centre < 0.02
