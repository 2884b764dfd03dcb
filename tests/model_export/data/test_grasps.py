"""Judging returned grasps (a position and an approach, not a cloud row) on the true
meshes: what the transfer evaluation scores the service's answers with."""

from __future__ import annotations

import numpy as np
import trimesh

from model_export.labels.grasps import judge_grasps
from model_export.objects.asset import asset_from_parts

from .conftest import SCENE_XY, box_asset, overhead_scene, pose_at

DOWN = np.array([0.0, 0.0, -1.0])
BOX = (0.10, 0.08, 0.05)
STICK = (0.30, 0.04, 0.04)


def _scene(extents=BOX):
    return overhead_scene([(box_asset(extents), pose_at(extents[2] / 2))])


def _top(x: float, y: float, extents=BOX) -> np.ndarray:
    return np.array([SCENE_XY[0] + x, SCENE_XY[1] + y, extents[2]])


def test_grasp_at_the_centre_of_the_top_succeeds():
    judged = judge_grasps(_scene(), [_top(0, 0)], [DOWN])
    assert judged.success[0] and judged.cause[0] == ""
    assert judged.instance[0] == 0 and judged.seal[0] > 0.99
    assert judged.angle_error_deg[0] < 0.5


def test_grasp_a_few_millimetres_off_the_surface_finds_the_true_contact():
    # Sensor noise puts the returned position above or below the true surface.
    judged = judge_grasps(_scene(), [_top(0, 0) + [0, 0, 0.004], _top(0, 0) - [0, 0, 0.004]],
                          [DOWN, DOWN])
    assert judged.success.all()
    np.testing.assert_allclose(judged.contact_m[:, 2], BOX[2], atol=1e-4)


def test_grasp_on_the_table_is_background():
    judged = judge_grasps(_scene(), [[SCENE_XY[0] + 0.2, SCENE_XY[1], 0.0]], [DOWN])
    assert not judged.success[0] and judged.cause[0] == "background"
    assert judged.instance[0] == -1 and np.isnan(judged.angle_error_deg[0])


def test_grasp_in_mid_air_meets_nothing_and_is_background():
    # 3 cm above the table beside the box: no true surface within the cup's reach.
    judged = judge_grasps(_scene(), [[SCENE_XY[0] + 0.2, SCENE_XY[1], 0.03]], [DOWN])
    assert judged.cause[0] == "background" and np.isnan(judged.contact_m[0]).all()


def test_grasp_over_the_edge_fails_the_seal_near_an_edge():
    judged = judge_grasps(_scene(), [_top(BOX[0] / 2 - 0.004, 0)], [DOWN])
    assert judged.cause[0] == "seal" and judged.near_edge[0]
    centre = judge_grasps(_scene(), [_top(0, 0)], [DOWN])
    assert not centre.near_edge[0]


def test_grasp_far_from_the_centre_of_mass_fails_the_wrench():
    # 12 cm along a 30 cm stick: the face seals, the lever is too long to hold.
    judged = judge_grasps(_scene(STICK), [_top(0.12, 0, STICK)], [DOWN])
    assert judged.seal[0] > 0.9 and judged.cause[0] == "wrench"


def test_the_returned_approach_is_judged_not_the_true_normal():
    tilt = np.deg2rad(30.0)
    tilted = np.array([np.sin(tilt), 0.0, -np.cos(tilt)])
    judged = judge_grasps(_scene(), [_top(0, 0), _top(0, 0)], [DOWN, tilted])
    assert abs(judged.angle_error_deg[1] - 30.0) < 0.5
    assert judged.seal[1] < judged.seal[0] and not judged.success[1]


def test_cup_body_hitting_a_neighbour_is_a_collision():
    # A low box beside a tall one: the cup on the low box's top, approaching tilted
    # toward the tall box, sweeps its body through it.
    low = box_asset((0.06, 0.06, 0.03))
    tall = asset_from_parts("tall", "box", [trimesh.creation.box(extents=(0.04, 0.06, 0.2))])
    scene = overhead_scene([(low, pose_at(0.015)),
                            (tall, pose_at(0.1, xy=SCENE_XY + [0.055, 0.0]))])
    tilt = np.deg2rad(40.0)
    approach = np.array([-np.sin(tilt), 0.0, -np.cos(tilt)])
    judged = judge_grasps(scene, [[SCENE_XY[0] + 0.015, SCENE_XY[1], 0.03]], [approach])
    assert judged.collision[0] and not judged.success[0]
