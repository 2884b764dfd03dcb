"""Bad or partial scenes still answer, with a warning: no support in view, one object
filling the image, a camera_to_base that disagrees with the support."""

from __future__ import annotations

import numpy as np
import pytest

from service.geometry.camera import CameraIntrinsics
from service.geometry.synthetic import Box, Scene, look_at, render_depth
from service.policies.analytic import AnalyticPolicy
from service.predictor import Predictor
from service.types import ExcludeSphere, PredictParams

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
    from service.predictor import UNSEEN_RANK_WEIGHT
    from service.scene import Instance
    from service.scene.model import UNSEEN_HOLE_FRACTION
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
    def instance(k: int, hole_fraction: float) -> Instance:
        return Instance(k, np.zeros(0, np.int64), positions[k], positions[k], np.zeros(3),
                        False, 100, hole_fraction)

    scene = SimpleNamespace(instances=(instance(0, UNSEEN_HOLE_FRACTION), instance(1, 0.0)))
    grasps = predictor._postprocess(cloud, verified, PredictParams(top_k=2), [], 0.01,
                                    scene)
    assert [g.instance for g in grasps] == [1, 0]
    assert [g.score for g in grasps] == [0.55, 0.6]
    plain = predictor._postprocess(cloud, verified, PredictParams(top_k=2), [], 0.01)
    assert [g.instance for g in plain] == [0, 1]


LID_BOX = Box(center_m=(0.0, 0.0, 0.04), size_m=(0.16, 0.12, 0.08))
LID_T = look_at(np.array([0.0, -0.001, 0.6]), np.zeros(3))


def _lid_read_in_patches(fractions: tuple[float, ...]) -> np.ndarray:
    """``LID_BOX`` from straight above, its top reading only in small square patches
    along its diagonal (at these fractions of its image extent): a shiny lid."""
    depth = render_depth(Scene(boxes=(LID_BOX,)), INTR, LID_T)
    top = np.isfinite(depth) & (depth < 0.6 - 0.06)
    vv, uu = np.nonzero(top)
    v, u = np.mgrid[0:depth.shape[0], 0:depth.shape[1]]
    keep = np.zeros(depth.shape, dtype=bool)
    for f in fractions:
        cu = uu.min() + (uu.max() - uu.min()) * f
        cv = vv.min() + (vv.max() - vv.min()) * f
        keep |= (np.abs(u - cu) < 6) & (np.abs(v - cv) < 6)
    return np.where(top & ~keep, np.nan, depth)


def test_of_an_objects_fragments_the_one_over_its_centre_is_tried_first(predictor) -> None:
    # A lid read only in three patches, two at corners and one at the centre: about the
    # centre of the holes they border only the central patch holds the box level.
    out = predictor.predict(_lid_read_in_patches((0.2, 0.5, 0.8)), INTR, LID_T,
                            PredictParams(top_k=3))
    assert out.grasps, out.warnings
    from service.predictor import STAND_IN_WARNING

    np.testing.assert_allclose(out.grasps[0].position_m[:2], LID_BOX.center_m[:2], atol=0.02)
    assert out.grasps[0].score > predictor.verify_params.unseen_centre_score
    assert not any(w.startswith(STAND_IN_WARNING) for w in out.warnings)


def test_no_candidate_stands_in_for_a_centre_the_sensor_read() -> None:
    # The same fragments form one group either way; where the centre patch reads, the
    # observed candidates judge it and no unverified stand-in is added.
    from service.geometry.preprocess import preprocess
    from service.policies.analytic import ANALYTIC_PREPROCESS
    from service.scene import build_scene
    from service.scoring.verify import unseen_centre_candidates

    for fractions, expected in (((0.2, 0.8), 1), ((0.2, 0.5, 0.8), 0)):
        cloud = preprocess(_lid_read_in_patches(fractions), INTR, LID_T, ANALYTIC_PREPROCESS)
        scene = build_scene(cloud)
        assert len({inst.hole_group for inst in scene.instances if inst.hole_group >= 0}) == 1
        assert len(unseen_centre_candidates(cloud, scene, 0.01)) == expected, fractions


def test_a_stand_in_respects_the_requests_mask_and_workspace(predictor) -> None:
    # The lid read at its corners, with a mask or a workspace that leaves its centre
    # out: no grasp there (the observed candidates come from the bounded cloud, the
    # stand-in must obey the same bounds).
    depth = _lid_read_in_patches((0.2, 0.8))
    free = predictor.predict(depth, INTR, LID_T, PredictParams(top_k=3))
    centre = np.array([0.0, 0.0, 0.08])
    assert np.linalg.norm(free.grasps[0].position_m - centre) < 0.015
    mask = np.zeros(depth.shape, dtype=bool)
    mask[:, :100] = True  # the lid's left part only
    masked = predictor.predict(depth, INTR, LID_T, PredictParams(top_k=3, mask=mask))
    assert all(mask[int(round(g.pixel_uv[1])), int(round(g.pixel_uv[0]))]
               for g in masked.grasps)
    box = PredictParams(top_k=3, workspace_min_base_m=np.array([-0.5, -0.5, -0.1]),
                        workspace_max_base_m=np.array([-0.02, 0.5, 0.5]))
    bounded = predictor.predict(depth, INTR, LID_T, box)
    assert all(g.position_m[0] <= -0.02 for g in bounded.grasps)


def test_the_stand_in_candidates_are_bounded_largest_group_first() -> None:
    # Two lids, each read only at two corners: a stand-in over each centre, and with a
    # bound of one, only the one over the lid with the larger fragment.
    from service.geometry.preprocess import preprocess
    from service.policies.analytic import ANALYTIC_PREPROCESS
    from service.scene import build_scene
    from service.scoring.verify import VerifyParams, unseen_centre_candidates

    lids = (Box(center_m=(-0.07, 0.0, 0.04), size_m=(0.11, 0.11, 0.08)),
            Box(center_m=(0.07, 0.0, 0.04), size_m=(0.11, 0.11, 0.08)))
    depth = render_depth(Scene(boxes=lids), INTR, LID_T)
    v, u = np.mgrid[0:depth.shape[0], 0:depth.shape[1]]
    keep = np.zeros(depth.shape, dtype=bool)
    for lid, half in zip(lids, (7, 5), strict=True):
        alone = render_depth(Scene(boxes=(lid,)), INTR, LID_T)
        vv, uu = np.nonzero(np.isfinite(alone) & (alone < 0.6 - 0.06))
        for f in (0.2, 0.8):
            cu = uu.min() + (uu.max() - uu.min()) * f
            cv = vv.min() + (vv.max() - vv.min()) * f
            keep |= (np.abs(u - cu) < half) & (np.abs(v - cv) < half)
    top = np.isfinite(depth) & (depth < 0.6 - 0.06)
    cloud = preprocess(np.where(top & ~keep, np.nan, depth), INTR, LID_T, ANALYTIC_PREPROCESS)
    scene = build_scene(cloud)
    both = unseen_centre_candidates(cloud, scene, 0.01)
    assert len(both) == 2
    base = both.positions_cam_m @ LID_T[:3, :3].T + LID_T[:3, 3]
    np.testing.assert_allclose(np.sort(base[:, 0]), [-0.07, 0.07], atol=0.015)
    one = unseen_centre_candidates(cloud, scene, 0.01, VerifyParams(unseen_centre_max=1))
    assert len(one) == 1
    first = one.positions_cam_m @ LID_T[:3, :3].T + LID_T[:3, 3]
    assert first[0, 0] < 0  # the lid whose patches are larger


def test_a_lid_read_only_at_its_corners_is_tried_over_its_centre_first(predictor) -> None:
    # Nothing verifies near the centre: the corner patches score low (far from it), and
    # the candidate over the centre of the holes, at the patches' height, comes first
    # with its own, unverified score; the answer says the sensor read little there.
    from service.predictor import STAND_IN_WARNING, UNSEEN_OBJECT_WARNING, stand_in_warning
    from service.scoring.verify import unseen_centre_candidates

    depth = _lid_read_in_patches((0.2, 0.8))
    out = predictor.predict(depth, INTR, LID_T, PredictParams(top_k=3))
    assert out.grasps, out.warnings
    first = out.grasps[0]
    np.testing.assert_allclose(first.position_m, [0.0, 0.0, 0.08], atol=0.015)
    np.testing.assert_allclose(first.approach, [0.0, 0.0, -1.0], atol=1e-6)
    assert first.score == predictor.verify_params.unseen_centre_score
    assert all(g.score < first.score for g in out.grasps[1:])
    assert any(w.startswith(UNSEEN_OBJECT_WARNING) for w in out.warnings)
    # The answer says which grasp no reading backs.
    assert [w for w in out.warnings if w.startswith(STAND_IN_WARNING)] == [
        stand_in_warning([0])]
    # A cell that excludes the spot (it failed there) gets the corners back.
    again = predictor.predict(depth, INTR, LID_T, PredictParams(
        top_k=3, exclude=(ExcludeSphere(np.array([0.0, 0.0, 0.08]), 0.02),)))
    assert again.grasps
    assert np.linalg.norm(again.grasps[0].position_m[:2]) > 0.03
    assert not any(w.startswith(STAND_IN_WARNING) for w in again.warnings)
    # A well-read box gives no such candidate.
    from service.geometry.preprocess import preprocess
    from service.policies.analytic import ANALYTIC_PREPROCESS
    from service.scene import build_scene

    whole = render_depth(Scene(boxes=(LID_BOX,)), INTR, LID_T)
    cloud = preprocess(whole, INTR, LID_T, ANALYTIC_PREPROCESS)
    assert len(unseen_centre_candidates(cloud, build_scene(cloud), 0.01)) == 0
