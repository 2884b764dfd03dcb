"""End to end through the real app and the real Predictor (analytic policy) on a
synthetic box-and-can scene whose geometry is known in closed form."""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.api import create_app
from service.geometry.camera import CameraIntrinsics
from service.geometry.synthetic import box_and_cylinder_scene, look_at, render_depth
from service.schemas import PredictResponse
from service.settings import Settings

INTRINSICS = CameraIntrinsics(fx=120.0, fy=120.0, cx=79.5, cy=59.5, width=160, height=120)
EYE_M = np.array([0.0, -0.3, 0.7])
BOX_TOP_Z_M = 0.10
CAN_TOP_Z_M = 0.12
#: Contact heights on a top face, allowing for 1 mm depth quantisation and the cup ring.
TOP_TOLERANCE_M = 0.01
TOP_K = 5
STAGES = {"decode", "backproject", "preprocess", "normals", "inference", "postprocess", "total"}


@pytest.fixture(scope="module")
def scene() -> tuple[np.ndarray, np.ndarray]:
    """(uint16 millimetre depth (H, W), T_base_cam (4, 4))."""
    T_base_cam = look_at(EYE_M, np.zeros(3))
    depth_m = render_depth(box_and_cylinder_scene(), INTRINSICS, T_base_cam)
    depth_mm = np.where(np.isfinite(depth_m), np.round(depth_m * 1000), 0).astype(np.uint16)
    return depth_mm, T_base_cam


@pytest.fixture
def real_client(h):
    """The real app: default analytic policy, real Predictor."""
    with h.TestClient(create_app(Settings())) as client:
        yield client


def _intrinsics_json() -> dict:
    i = INTRINSICS
    return {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy, "width": i.width, "height": i.height}


def _options(T_base_cam: np.ndarray, **extra) -> dict:
    return {"intrinsics": _intrinsics_json(), "camera_to_base": T_base_cam.tolist(),
            "top_k": TOP_K, "policy": "analytic", **extra}


def _check_top_face_grasps(body: dict) -> None:
    PredictResponse.model_validate(body)
    assert body["frame"] == "base"
    assert body["policy"] == "analytic" and body["model"]["name"] == "analytic"
    assert 1 <= len(body["grasps"]) <= TOP_K
    assert body["num_points"] > 0
    assert set(body["timings_ms"]) >= STAGES
    for rank, grasp in enumerate(body["grasps"]):
        assert grasp["rank"] == rank
        assert 0.0 <= grasp["score"] <= 1.0
        assert np.linalg.norm(grasp["quaternion"]) == pytest.approx(1.0, abs=1e-6)
        assert grasp["approach"][2] < -0.9  # top faces: the cup comes down
        u, v = grasp["pixel"]
        assert 0 <= u < INTRINSICS.width and 0 <= v < INTRINSICS.height
    top = body["grasps"][0]["position"][2]
    assert min(abs(top - BOX_TOP_Z_M), abs(top - CAN_TOP_Z_M)) < TOP_TOLERANCE_M
    scores = [g["score"] for g in body["grasps"]]
    assert scores[0] == max(scores)


def test_json_png_predict_grasps_the_top_faces(real_client, h, scene) -> None:
    depth_mm, T = scene
    body = {"depth": {"encoding": "png", "data": h.b64(h.png_bytes(depth_mm))},
            **_options(T)}
    response = real_client.post("/v1/predict", json=body)
    assert response.status_code == 200, response.text
    _check_top_face_grasps(response.json())


@pytest.mark.parametrize("encoder", ["npy_bytes", "tiff_bytes", "png_bytes"])
def test_multipart_formats_give_the_json_answer(real_client, h, scene,
                                                encoder: str) -> None:
    depth_mm, T = scene
    reference = real_client.post("/v1/predict", json={
        "depth": {"encoding": "raw", "data": h.b64(depth_mm.astype("<u2").tobytes()),
                  "dtype": "uint16", "width": INTRINSICS.width, "height": INTRINSICS.height},
        **_options(T)}).json()
    _check_top_face_grasps(reference)
    response = real_client.post(
        "/v1/predict", files={"depth": ("depth", getattr(h, encoder)(depth_mm))},
        data={"request": json.dumps(_options(T))},
    )
    assert response.status_code == 200, response.text
    assert response.json()["grasps"] == reference["grasps"]


def test_identity_extrinsics_answer_in_the_camera_frame(real_client, h, scene) -> None:
    depth_mm, _ = scene
    body = {"depth": {"encoding": "npy", "data": h.b64(h.npy_bytes(depth_mm))},
            "intrinsics": _intrinsics_json(), "top_k": 3}
    response = real_client.post("/v1/predict", json=body)
    assert response.status_code == 200, response.text
    answer = response.json()
    assert answer["frame"] == "camera"
    assert answer["grasps"] and all(g["position"][2] > 0 for g in answer["grasps"])


def test_all_invalid_depth_is_200_empty_with_a_warning(real_client, h, scene) -> None:
    _, T = scene
    blank = np.zeros((INTRINSICS.height, INTRINSICS.width), np.uint16)
    body = {"depth": {"encoding": "png", "data": h.b64(h.png_bytes(blank))},
            **_options(T)}
    response = real_client.post("/v1/predict", json=body)
    assert response.status_code == 200, response.text
    assert response.json()["grasps"] == []
    assert response.json()["warnings"]


def test_real_models_endpoint_names_the_analytic_policy(real_client) -> None:
    models = real_client.get("/v1/models").json()["models"]
    assert [m["policy"] for m in models] == ["analytic"]
    assert len(models[0]["sha256"]) == 64
