"""Predictor end to end on analytic scenes (no HTTP)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from service.errors import InvalidFieldError
from service.geometry.camera import CameraIntrinsics
from service.geometry.preprocess import Cloud, PreprocessParams
from service.geometry.synthetic import Box, Scene, box_and_cylinder_scene, look_at, render_depth
from service.geometry.transform import invert_rigid, transform_directions, transform_points
from service.policies import PolicyCandidates
from service.policies.analytic import WARN_UP_FROM_PLANE, AnalyticPolicy
from service.pose.grasp_pose import quaternion_to_rotation
from service.predictor import WARN_EMPTY_ROI, WARN_NO_DEPTH, Predictor
from service.types import ExcludeSphere, ModelIdentity, PredictParams

INTR = CameraIntrinsics(fx=310.0, fy=310.0, cx=159.5, cy=119.5, width=320, height=240)
T_BASE_CAM = look_at([0.05, -0.35, 0.65], [0.02, 0.02, 0.0])
DEPTH = render_depth(box_and_cylinder_scene(), INTR, T_BASE_CAM)
BOX_ONLY = render_depth(
    Scene(boxes=(Box(center_m=(0.0, 0.0, 0.05), size_m=(0.20, 0.15, 0.10)),)), INTR, T_BASE_CAM
)
BOX_TOP_Z = 0.10
STAGES = {"backproject", "preprocess", "normals", "inference", "postprocess", "total"}


@pytest.fixture(scope="module")
def predictor() -> Predictor:
    return Predictor({"analytic": AnalyticPolicy()}, "analytic")


def on_box_top(p: np.ndarray, tol: float = 0.005) -> bool:
    return abs(p[2] - BOX_TOP_Z) < tol and abs(p[0]) < 0.1 and abs(p[1]) < 0.075


def test_top_grasp_is_on_the_box_top_near_its_centre_approaching_down(
    predictor: Predictor,
) -> None:
    out = predictor.predict(BOX_ONLY, INTR, T_BASE_CAM, PredictParams(top_k=5))
    assert out.frame == "base" and out.policy == "analytic"
    assert set(out.timings_ms) >= STAGES
    assert out.model.name == "analytic" and len(out.model.sha256) == 64
    top = out.grasps[0]
    assert on_box_top(top.position_m)
    assert np.linalg.norm(top.position_m[:2]) < 0.03
    assert np.degrees(np.arccos(-top.approach[2])) < 5.0
    scores = [g.score for g in out.grasps]
    assert scores == sorted(scores, reverse=True) and 0 < scores[-1] <= scores[0] <= 1
    assert [g.rank for g in out.grasps] == list(range(len(out.grasps)))


def test_grasp_fields_are_consistent(predictor: Predictor) -> None:
    out = predictor.predict(DEPTH, INTR, T_BASE_CAM, PredictParams(top_k=10))
    T_cam_base = invert_rigid(T_BASE_CAM)
    for g in out.grasps:
        np.testing.assert_allclose(np.linalg.norm(g.approach), 1.0, atol=1e-9)
        np.testing.assert_allclose(g.normal, -g.approach, atol=1e-9)
        R = quaternion_to_rotation(g.quaternion_xyzw[None])[0]
        np.testing.assert_allclose(R[:, 2], g.approach, atol=1e-9)
        np.testing.assert_allclose(g.pregrasp_position_m, g.position_m - 0.05 * g.approach)
        cam = transform_points(T_cam_base, g.position_m[None])[0]
        uv = INTR.K @ (cam / cam[2])
        np.testing.assert_allclose(uv[:2], g.pixel_uv, atol=1e-3)


def test_identity_extrinsics_answer_in_the_camera_frame_with_a_gravity_warning(
    predictor: Predictor,
) -> None:
    out = predictor.predict(BOX_ONLY, INTR, np.eye(4), PredictParams(top_k=3))
    assert out.frame == "camera"
    assert WARN_UP_FROM_PLANE in out.warnings
    top_base = transform_points(T_BASE_CAM, out.grasps[0].position_m[None])[0]
    assert on_box_top(top_base)
    approach_base = transform_directions(T_BASE_CAM, out.grasps[0].approach[None])[0]
    assert np.degrees(np.arccos(-approach_base[2])) < 5.0


def test_all_nan_depth_gives_no_grasps_and_a_warning(predictor: Predictor) -> None:
    out = predictor.predict(
        np.full(DEPTH.shape, np.nan, np.float32), INTR, T_BASE_CAM, PredictParams()
    )
    assert out.grasps == [] and WARN_NO_DEPTH in out.warnings
    assert set(out.timings_ms) >= STAGES and out.num_points == 0


def test_empty_roi_gives_no_grasps_and_a_warning(predictor: Predictor) -> None:
    mask = np.zeros(DEPTH.shape, bool)
    out = predictor.predict(DEPTH, INTR, T_BASE_CAM, PredictParams(mask=mask))
    assert out.grasps == [] and WARN_EMPTY_ROI in out.warnings


def test_workspace_limits_the_grasps_to_the_can(predictor: Predictor) -> None:
    params = PredictParams(
        top_k=3,
        workspace_min_base_m=np.array([0.13, 0.05, 0.11]),
        workspace_max_base_m=np.array([0.23, 0.15, 0.2]),
    )
    out = predictor.predict(DEPTH, INTR, T_BASE_CAM, params)
    assert out.grasps
    for g in out.grasps:
        assert abs(g.position_m[2] - 0.12) < 0.005
        assert np.linalg.norm(g.position_m[:2] - [0.18, 0.10]) < 0.04


def test_exclude_and_min_separation_shape_the_fallback_list(predictor: Predictor) -> None:
    first = predictor.predict(DEPTH, INTR, T_BASE_CAM, PredictParams(top_k=1)).grasps[0]
    sphere = ExcludeSphere(center_base_m=first.position_m, radius_m=0.03)
    params = PredictParams(top_k=5, exclude=(sphere,), min_separation_m=0.04)
    out = predictor.predict(DEPTH, INTR, T_BASE_CAM, params)
    pos = np.array([g.position_m for g in out.grasps])
    assert np.all(np.linalg.norm(pos - first.position_m, axis=1) > 0.03)
    d = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    assert np.all(d[~np.eye(len(pos), dtype=bool)] >= 0.04)


def test_the_fallback_list_is_distinct_spots_a_cup_apart(predictor: Predictor) -> None:
    # Refined candidates converge on the best spot near them; each verified one keeps a
    # spot of its own, and without min_separation no two are closer than the cup.
    for cup in (0.01, 0.02):
        grasps = predictor.predict(BOX_ONLY, INTR, T_BASE_CAM,
                                   PredictParams(top_k=20, cup_radius_m=cup)).grasps
        pos = np.array([g.position_m for g in grasps])
        d = np.linalg.norm(pos[:, None] - pos[None], axis=2)
        assert len(grasps) >= 5 and d[~np.eye(len(pos), dtype=bool)].min() >= cup
        assert all(on_box_top(p) for p in pos)
        scores = [g.score for g in grasps]
        assert scores == sorted(scores, reverse=True)


def test_request_cup_radius_reaches_the_analytic_policy(predictor: Predictor) -> None:
    small = predictor.predict(DEPTH, INTR, T_BASE_CAM, PredictParams(cup_radius_m=0.01))
    large = predictor.predict(DEPTH, INTR, T_BASE_CAM, PredictParams(cup_radius_m=0.03))
    # A 3 cm cup does not fit on the 4 cm-radius can top near its rim, nor by box edges.
    assert len(large.grasps) <= len(small.grasps)
    assert large.grasps[0].score != small.grasps[0].score


def test_unknown_policy_is_an_invalid_field(predictor: Predictor) -> None:
    with pytest.raises(InvalidFieldError) as info:
        predictor.predict(DEPTH, INTR, T_BASE_CAM, PredictParams(policy="learned"))
    assert info.value.field == "policy"


@dataclass
class FixedPolicy:
    """A learned-style policy: ``candidates(cloud, timings, scene=...)`` only, cloud
    normals."""

    name: str = "learned"
    identity: ModelIdentity = ModelIdentity("fixed", "0", "0" * 64)
    preprocess_params: PreprocessParams = PreprocessParams(voxel_size_m=0.01)

    def candidates(self, cloud: Cloud, timings: dict[str, float] | None = None, *,
                   scene: object = None):
        n = min(20, len(cloud))
        rows = np.arange(0, len(cloud), max(1, len(cloud) // n))[:n]
        return PolicyCandidates(rows, np.linspace(0.9, 0.1, len(rows)), len(cloud))


def test_a_policy_without_request_options_plugs_in_and_results_follow_the_extrinsics() -> None:
    predictor = Predictor({"analytic": AnalyticPolicy(), "learned": FixedPolicy()}, "learned")
    cam = predictor.predict(DEPTH, INTR, np.eye(4), PredictParams(top_k=5))
    base = predictor.predict(DEPTH, INTR, T_BASE_CAM, PredictParams(top_k=5))
    assert base.policy == "learned" and base.model.name == "fixed"
    assert len(cam.grasps) == len(base.grasps) > 0
    # Verified against the same surface; only "up" differs a little (the support's
    # normal without extrinsics), so the top grasps agree to within a refinement step.
    c, b = cam.grasps[0], base.grasps[0]
    moved = transform_points(T_BASE_CAM, c.position_m[None])[0]
    assert np.linalg.norm(moved - b.position_m) < 0.016
    turned = transform_directions(T_BASE_CAM, c.normal[None])[0]
    assert np.degrees(np.arccos(np.clip(turned @ b.normal, -1, 1))) < 10.0


def test_one_shared_gather_scores_exactly_like_direct_queries() -> None:
    from service.geometry.preprocess import preprocess
    from service.policies.analytic import (
        ANALYTIC_PREPROCESS,
        GatheredSurface,
        footprint_normals,
        seal_query_radius,
    )
    from service.scoring.suction import DepthSurface, SuctionModelParams, seal_scores

    cloud = preprocess(BOX_ONLY, INTR, np.eye(4), ANALYTIC_PREPROCESS)
    surface = DepthSurface(cloud.depth_m, INTR, cloud.valid_mask)
    contacts = cloud.points_cam_m[::97].astype(np.float64)
    approaches = -footprint_normals(surface, contacts, 0.01)
    params = SuctionModelParams()
    radius = seal_query_radius(surface, contacts, 0.01, params)
    shared = seal_scores(GatheredSurface(surface, contacts, radius), contacts, approaches)
    direct = seal_scores(surface, contacts, approaches, 0.01, params)
    np.testing.assert_array_equal(shared, direct)
    assert (direct > 0.9).sum() > len(direct) / 2


def test_warm_up_answers_every_policy() -> None:
    calls: list[str] = []

    class Counting(AnalyticPolicy):
        def candidates_for_request(self, cloud, params, timings, *, scene=None):
            calls.append(params.policy)
            return super().candidates_for_request(cloud, params, timings, scene=scene)

    predictor = Predictor({"a": Counting(), "b": Counting()}, "a")
    assert predictor.warm_up() > 0.0
    assert sorted(calls) == ["a", "b"]


def test_a_policy_failing_its_warm_up_still_gets_a_predictor(caplog) -> None:
    """The server starts (and each request reports the policy's error) rather than
    dying at start-up over the warm-up frame."""
    from service.api.registry import default_predictor_factory

    class Broken(AnalyticPolicy):
        def candidates_for_request(self, cloud, params, timings, *, scene=None):
            raise RuntimeError("broken policy")

    predictor = default_predictor_factory({"a": Broken()}, "a")
    assert isinstance(predictor, Predictor)
    assert "warm-up failed" in caplog.text
