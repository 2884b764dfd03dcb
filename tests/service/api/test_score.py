"""``POST /v1/score`` end to end through the real app and Predictor, on the synthetic
box-and-can scene of ``test_predict_e2e``; and its agreement with ``/v1/predict``."""

from __future__ import annotations

import numpy as np
import pytest

from service.api import create_app
from service.geometry.camera import CameraIntrinsics
from service.geometry.synthetic import box_and_cylinder_scene, look_at, render_depth
from service.geometry.transform import transform_points
from service.policies.analytic import AnalyticPolicy
from service.predictor import Predictor
from service.schemas import ScoreResponse
from service.scoring.points import PointQuery
from service.settings import Settings
from service.types import PredictParams

INTRINSICS = CameraIntrinsics(fx=120.0, fy=120.0, cx=79.5, cy=59.5, width=160, height=120)
EYE_M = np.array([0.0, -0.3, 0.7])
#: Seal and wrench of a predicted grasp whose contact is a depth reading, re-scored at its
#: pixel by /v1/score, agree to this (same contact, instance, footprint, surface).
AGREEMENT_TOLERANCE = 1e-6
#: A grasp left at its original candidate sits on a voxel centroid, a fraction of a
#: millimetre from the reading of its pixel, which is what score scores.
SNAP_M = 1e-3
SNAP_TOLERANCE = 0.05


@pytest.fixture(scope="module")
def frame() -> tuple[np.ndarray, np.ndarray]:
    """(uint16 millimetre depth (H, W), T_base_cam (4, 4))."""
    T_base_cam = look_at(EYE_M, np.zeros(3))
    depth_m = render_depth(box_and_cylinder_scene(), INTRINSICS, T_base_cam)
    return np.where(np.isfinite(depth_m), np.round(depth_m * 1000), 0).astype(np.uint16), \
        T_base_cam


@pytest.fixture
def client(h):
    with h.TestClient(create_app(Settings())) as c:
        yield c


def _body(h, frame, points, **extra) -> dict:
    depth_mm, T = frame
    i = INTRINSICS
    return {"depth": {"encoding": "png", "data": h.b64(h.png_bytes(depth_mm))},
            "intrinsics": {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy,
                           "width": i.width, "height": i.height},
            "camera_to_base": T.tolist(), "points": points, **extra}


def test_score_reproduces_the_seal_and_wrench_of_predicted_grasps(frame) -> None:
    depth_mm, T = frame
    depth_m = depth_mm.astype(np.float32) * 1e-3
    depth_m[depth_mm == 0] = np.nan
    predictor = Predictor({"analytic": AnalyticPolicy()}, "analytic")
    prediction = predictor.predict(depth_m, INTRINSICS, T, PredictParams(top_k=5))
    assert prediction.grasps
    queries = [PointQuery(pixel_uv=g.pixel_uv) for g in prediction.grasps]
    scoring = predictor.score(depth_m, INTRINSICS, T, PredictParams(), queries)
    points = scoring.points
    assert points.valid.all()
    seal = np.array([g.seal for g in prediction.grasps])
    wrench = np.array([g.wrench for g in prediction.grasps])
    contacts = transform_points(T, points.contacts_cam_m)
    moved = np.linalg.norm(contacts - [g.position_m for g in prediction.grasps], axis=1)
    same = moved < 1e-9
    assert same.any() and np.all(moved <= SNAP_M)
    assert np.max(np.abs(points.seal - seal)[same]) <= AGREEMENT_TOLERANCE
    assert np.max(np.abs(points.wrench - wrench)[same]) <= AGREEMENT_TOLERANCE
    assert np.max(np.abs(points.seal - seal)) <= SNAP_TOLERANCE
    assert np.max(np.abs(points.wrench - wrench)) <= SNAP_TOLERANCE
    assert list(points.instance) == [g.instance for g in prediction.grasps]


def test_score_answers_pixels_and_positions_on_the_predicted_contacts(client, h, frame) -> None:
    predict_body = {k: v for k, v in _body(h, frame, []).items() if k != "points"}
    predicted = client.post("/v1/predict", json={**predict_body, "policy": "analytic",
                                                 "top_k": 3})
    assert predicted.status_code == 200, predicted.text
    grasps = predicted.json()["grasps"]
    points = [{"pixel": g["pixel"]} for g in grasps] + [{"position": grasps[0]["position"]}]
    response = client.post("/v1/score", json=_body(h, frame, points))
    assert response.status_code == 200, response.text
    body = ScoreResponse.model_validate(response.json())
    assert body.frame == "base" and [s.index for s in body.scores] == list(range(len(points)))
    for grasp, score in zip(grasps + grasps[:1], body.scores, strict=True):
        assert score.valid and score.score is None  # no scorer without a model bundle
        np.testing.assert_allclose(score.position, grasp["position"], atol=SNAP_M)
        np.testing.assert_allclose(score.normal, grasp["normal"], atol=SNAP_TOLERANCE)
        np.testing.assert_allclose(score.approach, np.negative(score.normal), atol=1e-9)
        assert score.quality == pytest.approx(score.seal * score.wrench * (not score.collision))
        assert score.instance == grasp["instance"]


def test_score_marks_points_off_every_surface_invalid_with_a_reason(client, h, frame) -> None:
    depth_mm, T = frame
    points = [{"pixel": [500, 10]}, {"position": [0.0, 0.0, 0.3]}, {"position": [0, 0, 5.0]}]
    response = client.post("/v1/score", json=_body(h, frame, points))
    assert response.status_code == 200, response.text
    scores = response.json()["scores"]
    assert [s["valid"] for s in scores] == [False, False, False]
    assert "outside the image" in scores[0]["reason"]
    assert "off the observed surface" in scores[1]["reason"]
    assert scores[2]["reason"] == "behind the camera"
    assert all(s["seal"] is None and s["score"] is None for s in scores)


def test_score_uses_a_given_approach(client, h, frame) -> None:
    straight = client.post("/v1/score", json=_body(h, frame, [{"pixel": [80, 60]}])).json()
    tilted = client.post("/v1/score", json=_body(
        h, frame, [{"pixel": [80, 60], "approach": [1.0, 0.0, -1.0]}])).json()
    a = tilted["scores"][0]["approach"]
    np.testing.assert_allclose(a, np.array([1.0, 0.0, -1.0]) / np.sqrt(2), atol=1e-9)
    assert tilted["scores"][0]["seal"] != straight["scores"][0]["seal"]


def test_score_answers_the_scene_model_when_asked(client, h, frame) -> None:
    body = client.post("/v1/score", json=_body(h, frame, [{"pixel": [80, 60]}],
                                               include_scene=True)).json()
    scene = body["scene"]
    assert scene["up_source"] == "extrinsics" and scene["support"] is not None
    grid = scene["grid"]
    assert len(grid["labels"]) == len(grid["depth_m"]) == grid["width"] * grid["height"]
    assert -2 in grid["labels"] and len(scene["instances"]) >= 2
    assert len(scene["points"]) == 3 * len(scene["point_labels"])


@pytest.mark.parametrize(("extra", "names"), [
    ({"points": []}, "points"),
    ({"points": [{"pixel": [1, 2], "position": [0, 0, 1]}]}, "points[0]"),
    ({"points": [{"pixel": [1, 2]}] * 257}, "points"),
    ({"points": [{"pixel": [1, 2], "approach": [0, 0, 0]}]}, "points[0]"),
    ({"points": [{"pixel": [1, 2]}], "top_k": 3}, "top_k"),
])
def test_score_rejects_invalid_points_with_422_naming_the_field(client, h, frame, extra,
                                                               names) -> None:
    body = {**_body(h, frame, []), **extra}
    h.assert_error(client.post("/v1/score", json=body), 422, "invalid_field", names)


def test_score_serves_the_bundled_single_point_scorer(h, frame) -> None:
    from service.models import BUNDLED_MODEL_DIR

    with h.TestClient(create_app(Settings(model_dir=BUNDLED_MODEL_DIR))) as c:
        body = c.post("/v1/score", json=_body(h, frame, [{"pixel": [80, 60]},
                                                         {"pixel": [500, 1]}])).json()
    assert body["scorer"]["name"] == "suction-single-point"
    assert 0.0 <= body["scores"][0]["score"] <= 1.0
    assert body["scores"][1]["score"] is None


def test_a_points_score_does_not_depend_on_the_other_points_asked_with_it() -> None:
    # A wall 0.6 m away, read densely on the left and at every third pixel row and column
    # on the right: a point on the sparse part asked beside one on the dense part must
    # not change the dense point's seal (its readings gathered as widely as its own ring
    # needs, not as the sparse point's).
    intr = CameraIntrinsics(fx=600.0, fy=600.0, cx=319.5, cy=239.5, width=640, height=480)
    depth_m = np.full((480, 640), 0.6, dtype=np.float32)
    v, u = np.mgrid[0:480, 0:640]
    depth_m[(u >= 400) & ((u % 3 != 0) | (v % 3 != 0))] = np.nan
    predictor = Predictor({"analytic": AnalyticPolicy()}, "analytic")
    dense = PointQuery(pixel_uv=np.array([200.0, 240.0]))
    sparse = PointQuery(pixel_uv=np.array([540.0, 240.0]))
    alone = predictor.score(depth_m, intr, np.eye(4), PredictParams(), [dense]).points
    both = predictor.score(depth_m, intr, np.eye(4), PredictParams(), [dense, sparse]).points
    assert both.valid.all()
    assert alone.seal[0] == both.seal[0] and alone.seal[0] > 0.99
