"""Bad or partial scenes still answer, with a warning: no support in view, one object
filling the image, a camera_to_base that disagrees with the support."""

from __future__ import annotations

import numpy as np
import pytest

from service.geometry.camera import CameraIntrinsics
from service.geometry.synthetic import Box, Scene, look_at, render_depth
from service.policies.analytic import AnalyticPolicy
from service.predictor import Predictor
from service.types import PredictParams

INTR = CameraIntrinsics(fx=300.0, fy=300.0, cx=159.5, cy=119.5, width=320, height=240)


@pytest.fixture(scope="module")
def predictor() -> Predictor:
    return Predictor({"analytic": AnalyticPolicy()}, "analytic")


def test_a_box_filling_the_view_is_grasped_with_a_warning(predictor) -> None:
    T = look_at(np.array([0.0, 0.0, 0.5]) + [0.0, -0.001, 0.0], np.zeros(3))
    big = Box(center_m=(0.0, 0.0, 0.1), size_m=(2.0, 2.0, 0.2))  # its top fills the image
    depth = render_depth(Scene(boxes=(big,)), INTR, T)
    out = predictor.predict(depth, INTR, T, PredictParams(top_k=3))
    assert out.grasps, out.warnings
    assert out.warnings
    assert abs(out.grasps[0].position_m[2] - 0.2) < 0.01


def test_no_support_in_view_answers_with_a_warning(predictor) -> None:
    T = look_at(np.array([0.0, -0.6, 0.3]), np.array([0.0, 0.0, 0.3]))
    wall = Box(center_m=(0.0, 0.0, 0.5), size_m=(2.0, 0.1, 1.0))
    depth = render_depth(Scene(table_z_m=-5.0, boxes=(wall,)), INTR, T)
    out = predictor.predict(depth, INTR, T, PredictParams(top_k=3))
    assert any("no support plane" in w for w in out.warnings)
    assert all(np.isfinite(g.position_m).all() for g in out.grasps)


def test_extrinsics_tilted_against_the_support_are_warned_about(predictor) -> None:
    T = look_at(np.array([0.05, -0.3, 0.6]), np.array([0.0, 0.0, 0.0]))
    depth = render_depth(Scene(boxes=(Box(center_m=(0.0, 0.0, 0.05),
                                          size_m=(0.2, 0.15, 0.1)),)), INTR, T)
    c, s = np.cos(np.radians(45)), np.sin(np.radians(45))
    tilt = np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])
    out = predictor.predict(depth, INTR, tilt @ T, PredictParams(top_k=3))
    assert any("check the extrinsics" in w for w in out.warnings)


def test_a_low_best_score_says_so(predictor) -> None:
    # A thin 4 mm rod: nothing on it seals a 1 cm cup.
    T = look_at(np.array([0.0, -0.2, 0.5]), np.zeros(3))
    rod = Box(center_m=(0.0, 0.0, 0.01), size_m=(0.2, 0.004, 0.02))
    depth = render_depth(Scene(boxes=(rod,)), INTR, T)
    out = predictor.predict(depth, INTR, T, PredictParams(top_k=3))
    assert out.grasps and out.grasps[0].score < 0.3
    assert any("re-imaging" in w for w in out.warnings)


def test_an_object_the_sensor_read_little_of_is_warned_about(predictor) -> None:
    # A box whose top reads nothing but scattered patches (a shiny lid): the answer says
    # that the sensor read little of the object under its best grasp; the whole box
    # does not.
    from service.predictor import UNSEEN_OBJECT_WARNING

    T = look_at(np.array([0.0, -0.2, 0.5]), np.zeros(3))
    box = Box(center_m=(0.0, 0.0, 0.04), size_m=(0.14, 0.1, 0.08))
    depth = render_depth(Scene(boxes=(box,)), INTR, T)
    whole = predictor.predict(depth, INTR, T, PredictParams(top_k=3))
    assert whole.grasps
    assert not any(w.startswith(UNSEEN_OBJECT_WARNING) for w in whole.warnings)
    top = np.isfinite(depth) & (depth < np.nanpercentile(depth, 30))
    v, u = np.mgrid[0:depth.shape[0], 0:depth.shape[1]]
    patches = ((u // 12) % 3 == 0) & ((v // 12) % 3 == 0)
    holed = np.where(top & ~patches, np.nan, depth)
    out = predictor.predict(holed, INTR, T, PredictParams(top_k=3))
    assert out.grasps, out.warnings
    assert any(w.startswith(UNSEEN_OBJECT_WARNING) for w in out.warnings), out.warnings


def test_a_well_read_object_is_tried_before_a_comparable_one_the_sensor_read_little_of(
        predictor) -> None:
    # Two candidates scoring alike: the one on the fragmented object (most of its cells
    # next to missing depth) is ranked after the other; each keeps its own score.
    from types import SimpleNamespace

    from service.geometry.preprocess import Cloud
    from service.predictor import UNSEEN_HOLE_FRACTION, UNSEEN_RANK_WEIGHT
    from service.scoring.verify import VerifiedCandidates

    assert UNSEEN_RANK_WEIGHT < 1.0
    positions = np.array([[0.0, 0.0, 0.5], [0.1, 0.0, 0.5]])
    scores = np.array([0.6, 0.55])
    assert scores[0] * UNSEEN_RANK_WEIGHT < scores[1] < scores[0]
    verified = VerifiedCandidates(
        positions, np.tile([0.0, 0.0, -1.0], (2, 1)), np.zeros((2, 2)), scores,
        scores, np.ones(2), np.ones(2), np.ones(2), np.zeros(2, bool),
        np.array([0, 1]), np.array([0, 1]))
    cloud = Cloud(points_cam_m=positions.astype(np.float32),
                  points_base_m=positions.astype(np.float32),
                  normals_cam=np.tile(np.float32([0, 0, -1]), (2, 1)),
                  normals_base=np.tile(np.float32([0, 0, -1]), (2, 1)),
                  pixels_uv=np.zeros((2, 2), np.float32), T_base_cam=np.eye(4),
                  frame="camera")
    scene = SimpleNamespace(instances=(SimpleNamespace(hole_fraction=UNSEEN_HOLE_FRACTION),
                                       SimpleNamespace(hole_fraction=0.0)))
    grasps = predictor._postprocess(cloud, verified, PredictParams(top_k=2), [], 0.01,
                                    scene)
    assert [g.instance for g in grasps] == [1, 0]
    assert [g.score for g in grasps] == [0.55, 0.6]
    plain = predictor._postprocess(cloud, verified, PredictParams(top_k=2), [], 0.01)
    assert [g.instance for g in plain] == [0, 1]
