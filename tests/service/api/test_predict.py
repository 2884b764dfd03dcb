"""Predict through the real app (probe predictor): every encoding, both content types."""

from __future__ import annotations

import json

import numpy as np
import pytest

NEAREST_PIXEL = [5.0, 3.0]  # (u, v) of the 600 mm pixel of depth_mm()
VALID_PIXELS = 6 * 8 - 2


def _assert_probe_answer(body: dict, h) -> None:
    assert body["grasps"][0]["pixel"] == NEAREST_PIXEL
    assert body["grasps"][0]["position"][2] == pytest.approx(0.6, rel=1e-6)
    assert body["num_points"] == VALID_PIXELS


def test_json_png_predict_answers_the_decoded_depth(client, h) -> None:
    response = client.post("/v1/predict", json=h.json_request())
    assert response.status_code == 200, response.text
    body = response.json()
    _assert_probe_answer(body, h)
    assert body["frame"] == "camera"
    assert body["policy"] == "analytic"
    assert body["model"] == {"name": "analytic", "version": "test", "sha256": "a" * 64}


def test_json_npy_uint16_predict(client, h) -> None:
    depth = {"encoding": "npy", "data": h.b64(h.npy_bytes(h.depth_mm()))}
    response = client.post("/v1/predict", json=h.json_request(depth))
    assert response.status_code == 200, response.text
    _assert_probe_answer(response.json(), h)


def test_json_npy_float32_metres_ignores_scale(client, h) -> None:
    depth_m = h.depth_mm().astype(np.float32) / 1000
    depth_m[0, :2] = np.nan
    depth = {"encoding": "npy", "data": h.b64(h.npy_bytes(depth_m)), "scale": 0.5}
    response = client.post("/v1/predict", json=h.json_request(depth))
    assert response.status_code == 200, response.text
    _assert_probe_answer(response.json(), h)


def test_json_raw_predict(client, h) -> None:
    raw = h.depth_mm().astype("<u2").tobytes()
    depth = {"encoding": "raw", "data": h.b64(raw), "dtype": "uint16",
             "width": h.WIDTH, "height": h.HEIGHT}
    response = client.post("/v1/predict", json=h.json_request(depth))
    assert response.status_code == 200, response.text
    _assert_probe_answer(response.json(), h)


def test_depth_scale_applies_to_uint16(client, h) -> None:
    depth = {"encoding": "png", "data": h.b64(h.png_bytes(h.depth_mm())), "scale": 0.0001}
    response = client.post("/v1/predict", json=h.json_request(depth))
    assert response.json()["grasps"][0]["position"][2] == pytest.approx(0.06, rel=1e-6)


@pytest.mark.parametrize("encoder", ["png_bytes", "npy_bytes", "tiff_bytes"])
def test_multipart_predict_each_file_format(client, h, encoder: str) -> None:
    data = getattr(h, encoder)(h.depth_mm())
    options = {"intrinsics": h.INTRINSICS, "top_k": 3}
    response = client.post("/v1/predict", files={"depth": ("depth.bin", data)},
                           data={"request": json.dumps(options)})
    assert response.status_code == 200, response.text
    _assert_probe_answer(response.json(), h)


def test_multipart_scale_part(client, h) -> None:
    response = client.post(
        "/v1/predict", files={"depth": ("d.png", h.png_bytes(h.depth_mm()))},
        data={"request": json.dumps({"intrinsics": h.INTRINSICS}), "scale": "0.002"},
    )
    assert response.json()["grasps"][0]["position"][2] == pytest.approx(1.2, rel=1e-6)


def test_multipart_mask_file_part_restricts_grasps(client, h) -> None:
    mask = np.zeros((h.HEIGHT, h.WIDTH), np.uint8)
    mask[1, 1] = 1
    response = client.post(
        "/v1/predict",
        files={"depth": ("d.png", h.png_bytes(h.depth_mm())), "mask": ("m.png", h.png_bytes(mask))},
        data={"request": json.dumps({"intrinsics": h.INTRINSICS})},
    )
    assert response.status_code == 200, response.text
    assert response.json()["grasps"][0]["pixel"] == [1.0, 1.0]
    assert response.json()["num_points"] == 1


def test_json_mask_reaches_the_predictor(h) -> None:
    mask = np.zeros((h.HEIGHT, h.WIDTH), bool)
    mask[2, 6] = True
    with h.probe_client() as (client, stack):
        response = client.post("/v1/predict",
                               json=h.json_request(mask=h.b64(h.npy_bytes(mask))))
        assert response.status_code == 200, response.text
        params = stack.predictors[0].calls[-1]
    np.testing.assert_array_equal(params.mask, mask)
    assert response.json()["grasps"][0]["pixel"] == [6.0, 2.0]


def test_legacy_predict_path_answers_identically(client, h) -> None:
    request = h.json_request()
    first = client.post("/v1/predict", json=request).json()
    second = client.post("/predict", json=request).json()
    for key in ("grasps", "frame", "model", "num_points", "warnings", "policy"):
        assert first[key] == second[key]


def test_options_become_predict_params(h) -> None:
    options = {
        "top_k": 7, "min_separation": 0.02, "max_approach_angle_deg": 30.0,
        "approach_axis": [0.0, 0.0, -2.0], "cup_radius": 0.015, "depth_range": [0.1, 1.5],
        "workspace": {"min": [-1, -1, 0], "max": [1, 1, 2]},
        "exclude": [{"position": [0.1, 0.2, 0.3], "radius": 0.05}],
    }
    with h.probe_client() as (client, stack):
        assert client.post("/v1/predict", json=h.json_request(**options)).status_code == 200
        params = stack.predictors[0].calls[-1]
    assert params.top_k == 7 and params.policy == "analytic"
    assert params.min_separation_m == 0.02 and params.cup_radius_m == 0.015
    assert params.depth_range_m == (0.1, 1.5)
    np.testing.assert_allclose(params.approach_axis_base, [0, 0, -1])
    np.testing.assert_allclose(params.workspace_max_base_m, [1, 1, 2])
    np.testing.assert_allclose(params.exclude[0].center_base_m, [0.1, 0.2, 0.3])
    assert params.exclude[0].radius_m == 0.05


def test_timings_have_decode_and_total_covering_the_stages(client, h) -> None:
    timings = client.post("/v1/predict", json=h.json_request()).json()["timings_ms"]
    assert {"decode", "backproject", "inference", "queue", "total"} <= set(timings)
    stages = sum(v for k, v in timings.items() if k != "total")
    assert timings["total"] >= stages - 0.3  # the probe's fixed stage times are not measured


def test_request_id_is_echoed(client, h) -> None:
    response = client.post("/v1/predict", json=h.json_request(),
                           headers={"X-Request-ID": "cell-7:pick-0042"})
    assert response.headers["X-Request-ID"] == "cell-7:pick-0042"
    assert response.json()["request_id"] == "cell-7:pick-0042"


@pytest.mark.parametrize("bad_id", ["", "x" * 200, "two words", "id\twith\ttabs", "../../etc"])
def test_insane_request_id_is_replaced(client, h, bad_id: str) -> None:
    response = client.post("/v1/predict", json=h.json_request(), headers={"X-Request-ID": bad_id})
    assert response.headers["X-Request-ID"] != bad_id
    assert len(response.headers["X-Request-ID"]) == 32
    assert response.json()["request_id"] == response.headers["X-Request-ID"]


def test_request_ids_are_unique_when_generated(client) -> None:
    ids = {client.get("/healthz").headers["X-Request-ID"] for _ in range(5)}
    assert len(ids) == 5


def test_all_invalid_depth_is_200_with_no_grasps(client, h) -> None:
    depth = {"encoding": "png", "data": h.b64(h.png_bytes(np.zeros((h.HEIGHT, h.WIDTH),
                                                                    np.uint16)))}
    response = client.post("/v1/predict", json=h.json_request(depth))
    assert response.status_code == 200
    assert response.json()["grasps"] == []
    assert response.json()["warnings"]


def test_approach_axis_of_extreme_magnitude_is_normalised(h) -> None:
    axis = [1e-300, 1.7e19, -1.7976931348623157e308]
    with h.probe_client() as (client, stack):
        response = client.post("/v1/predict", json=h.json_request(
            approach_axis=axis, max_approach_angle_deg=30.0))
        assert response.status_code == 200, response.text
        params = stack.predictors[0].calls[-1]
    np.testing.assert_allclose(params.approach_axis_base, [0.0, 0.0, -1.0], atol=1e-12)
