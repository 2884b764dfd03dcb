"""Learned models through the real app: verified before ready, listed, selectable."""

from __future__ import annotations

import base64
import io
import logging
import shutil
import warnings

import numpy as np
import pytest
from starlette.exceptions import StarletteDeprecationWarning

with warnings.catch_warnings():
    # Starlette deprecates its TestClient over plain httpx (it wants httpx2) at import
    # time; the client still works and these tests do not depend on httpx2.
    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from fastapi.testclient import TestClient

from service.api.app import create_app
from service.geometry.camera import CameraIntrinsics
from service.geometry.synthetic import box_and_cylinder_scene, look_at, render_depth
from service.inference.manifest import MODEL_FILE, read_manifest
from service.settings import Settings

INTRINSICS = CameraIntrinsics(fx=300.0, fy=300.0, cx=159.5, cy=119.5, width=320, height=240)
EYE_M = (0.05, -0.35, 0.6)


def _predict_body(**options):
    T_base_cam = look_at(np.array(EYE_M), np.zeros(3))
    depth_m = render_depth(box_and_cylinder_scene(), INTRINSICS, T_base_cam)
    buffer = io.BytesIO()
    np.save(buffer, np.nan_to_num(depth_m, nan=0.0).astype(np.float32))
    return {
        "depth": {"encoding": "npy", "data": base64.b64encode(buffer.getvalue()).decode()},
        "intrinsics": {"fx": INTRINSICS.fx, "fy": INTRINSICS.fy, "cx": INTRINSICS.cx,
                       "cy": INTRINSICS.cy, "width": INTRINSICS.width,
                       "height": INTRINSICS.height},
        "camera_to_base": T_base_cam.tolist(),
        "top_k": 5,
        **options,
    }


@pytest.fixture(scope="module")
def models_dir(bundle_dir, tmp_path_factory):
    """A model directory holding the small bundle under its own name."""
    root = tmp_path_factory.mktemp("models")
    shutil.copytree(bundle_dir, root / "small")
    return root


@pytest.fixture(scope="module")
def client(models_dir):
    with TestClient(create_app(Settings(model_dir=models_dir))) as test_client:
        yield test_client


def test_ready_with_a_verified_learned_model(client):
    response = client.get("/readyz")
    assert response.status_code == 200, response.text
    assert "inference-test-net" in response.json()["detail"]


def test_models_lists_the_manifest(client, bundle_dir):
    manifest = read_manifest(bundle_dir)
    cards = {c["name"]: c for c in client.get("/v1/models").json()["models"]}
    card = cards[manifest.name]
    assert card["policy"] == "learned" and card["default"] is True
    assert card["sha256"] == manifest.sha256 and card["version"] == manifest.version
    assert card["num_points"] == manifest.num_points
    assert [i["name"] for i in card["inputs"]] == ["points", "normals"]


def test_predict_defaults_to_the_learned_model(client, bundle_dir):
    manifest = read_manifest(bundle_dir)
    response = client.post("/v1/predict", json=_predict_body())
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["policy"] == "learned"
    assert body["model"] == {"name": manifest.name, "version": manifest.version,
                             "sha256": manifest.sha256}
    assert 0 < len(body["grasps"]) <= 5
    assert body["num_points"] == manifest.num_points
    assert "inference" in body["timings_ms"]


def test_request_may_name_a_loaded_model(client, bundle_dir):
    name = read_manifest(bundle_dir).name
    assert client.post("/v1/predict", json=_predict_body(model=name)).status_code == 200
    response = client.post("/v1/predict", json=_predict_body(model="no-such-model"))
    assert response.status_code == 422
    assert "no-such-model" in response.json()["error"]["message"]


def test_tampered_model_keeps_readyz_503_with_a_clear_log(bundle_dir, tmp_path, caplog):
    root = tmp_path / "models"
    shutil.copytree(bundle_dir, root / "small")
    model = root / "small" / MODEL_FILE
    data = bytearray(model.read_bytes())
    data[len(data) // 3] ^= 0xFF
    model.write_bytes(bytes(data))
    with caplog.at_level(logging.ERROR), \
            TestClient(create_app(Settings(model_dir=root))) as tampered:
        response = tampered.get("/readyz")
        assert response.status_code == 503
        assert "sha256" in response.json()["error"]["message"]
        assert tampered.post("/v1/predict", json=_predict_body()).status_code == 503
    logged = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert any("sha256" in m and "refusing to load" in m for m in logged), logged
