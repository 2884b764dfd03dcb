"""Every malformed request gets a 4xx with the fixed error body naming the field, and
the server keeps answering afterwards."""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st


def _png_claiming(width: int, height: int) -> bytes:
    """A ~100-byte PNG whose header claims ``width`` x ``height`` 16-bit pixels."""
    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 256)

    def chunk(kind: bytes, payload: bytes) -> bytes:
        return (struct.pack(">I", len(payload)) + kind + payload
                + struct.pack(">I", zlib.crc32(kind + payload)))

    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat)


def _post(client, body) -> object:
    return client.post("/v1/predict", content=json.dumps(body),
                       headers={"Content-Type": "application/json"})


def test_missing_intrinsics_is_422(client, h) -> None:
    body = h.json_request()
    del body["intrinsics"]
    h.assert_error(_post(client, body), 422, "invalid_field", "intrinsics: Field required")


def test_missing_nested_field_names_its_path(client, h) -> None:
    body = h.json_request()
    del body["intrinsics"]["cy"]
    h.assert_error(_post(client, body), 422, names="intrinsics.cy: Field required")


def test_unknown_field_is_422(client, h) -> None:
    h.assert_error(_post(client, h.json_request(topk=3)), 422, names="topk: Extra inputs")


def test_fx_zero_is_422_naming_fx(client, h) -> None:
    body = h.json_request()
    body["intrinsics"]["fx"] = 0
    h.assert_error(_post(client, body), 422, "invalid_field",
                   "intrinsics.fx: Input should be greater than 0")


@pytest.mark.parametrize("field", ["cx", "skew"])
def test_nan_intrinsics_is_422(client, h, field: str) -> None:
    body = h.json_request()
    body["intrinsics"][field] = float("nan")
    h.assert_error(_post(client, body), 422, names=f"intrinsics.{field}")


def test_nan_in_camera_to_base_is_422(client, h) -> None:
    T = np.eye(4).tolist()
    T[1][3] = float("nan")
    h.assert_error(_post(client, h.json_request(camera_to_base=T)), 422, names="camera_to_base")


def test_infinite_depth_range_is_422(client, h) -> None:
    h.assert_error(_post(client, h.json_request(depth_range=[0.1, float("inf")])), 422,
                   names="depth_range")


def test_scaled_extrinsics_are_422_non_rigid(client, h) -> None:
    T = (np.eye(4) * 2.0)
    T[3, 3] = 1.0
    error = h.assert_error(client.post("/v1/predict", json=h.json_request(
        camera_to_base=T.tolist())), 422, "invalid_field", "camera_to_base")
    assert "orthonormal" in error["message"]


def test_reflecting_extrinsics_are_422(client, h) -> None:
    T = np.diag([1.0, 1.0, -1.0, 1.0])
    error = h.assert_error(client.post("/v1/predict", json=h.json_request(
        camera_to_base=T.tolist())), 422, "invalid_field", "camera_to_base")
    assert "reflection" in error["message"]


def test_extrinsics_of_wrong_shape_are_422(client, h) -> None:
    h.assert_error(client.post("/v1/predict", json=h.json_request(
        camera_to_base=[[1, 0, 0], [0, 1, 0], [0, 0, 1]])), 422, names="camera_to_base")


@pytest.mark.parametrize("top_k", [0, 101, -1])
def test_top_k_out_of_range_is_422(client, h, top_k: int) -> None:
    h.assert_error(client.post("/v1/predict", json=h.json_request(top_k=top_k)), 422,
                   names="top_k")


def test_unknown_policy_is_422(client, h) -> None:
    h.assert_error(client.post("/v1/predict", json=h.json_request(policy="magic")), 422,
                   names="policy")


def test_unknown_encoding_is_422(client, h) -> None:
    depth = {"encoding": "jpeg", "data": h.b64(b"abc")}
    h.assert_error(client.post("/v1/predict", json=h.json_request(depth)), 422,
                   names="depth.encoding")


def test_invalid_json_is_422(client) -> None:
    response = client.post("/v1/predict", content=b'{"depth": ',
                           headers={"Content-Type": "application/json"})
    assert response.status_code == 422
    assert "Invalid JSON" in response.json()["error"]["message"]


def test_body_that_is_not_an_object_is_422(client) -> None:
    response = client.post("/v1/predict", json=[1, 2, 3])
    assert response.status_code == 422


def test_bad_base64_is_400_naming_depth_data(client, h) -> None:
    depth = {"encoding": "png", "data": "@@not base64@@"}
    h.assert_error(client.post("/v1/predict", json=h.json_request(depth)), 400,
                   "undecodable_image", "depth.data: is not valid base64")


def test_truncated_png_is_400(client, h) -> None:
    rng = np.random.default_rng(3)
    data = h.png_bytes(rng.integers(1, 5000, (h.HEIGHT, h.WIDTH), dtype=np.uint16))
    depth = {"encoding": "png", "data": h.b64(data[: len(data) // 2])}
    h.assert_error(client.post("/v1/predict", json=h.json_request(depth)), 400,
                   "undecodable_image", "depth.data")


def test_png_that_is_not_png_is_400(client, h) -> None:
    depth = {"encoding": "png", "data": h.b64(h.npy_bytes(h.depth_mm()))}
    h.assert_error(client.post("/v1/predict", json=h.json_request(depth)), 400,
                   names="depth.data: is not a PNG")


def test_8bit_png_is_422_saying_why(client, h) -> None:
    depth = {"encoding": "png", "data": h.b64(h.png_bytes(np.ones((h.HEIGHT, h.WIDTH),
                                                                   np.uint8)))}
    error = h.assert_error(client.post("/v1/predict", json=h.json_request(depth)), 422,
                           names="depth.data")
    assert "16-bit grayscale, got 8-bit" in error["message"]


def test_rgb_png_is_422_saying_why(client, h) -> None:
    rgb = np.ones((h.HEIGHT, h.WIDTH, 3), np.uint8)
    depth = {"encoding": "png", "data": h.b64(h.png_bytes(rgb))}
    error = h.assert_error(client.post("/v1/predict", json=h.json_request(depth)), 422,
                           names="depth.data")
    assert "RGB" in error["message"]


def test_decompression_bomb_png_is_413(client, h) -> None:
    bomb = _png_claiming(100_000, 100_000)
    assert len(bomb) < 200
    depth = {"encoding": "png", "data": h.b64(bomb)}
    h.assert_error(client.post("/v1/predict", json=h.json_request(depth)), 413,
                   "payload_too_large", "100000x100000")


def test_image_over_pixel_limit_is_413(h) -> None:
    with h.probe_client(h.Settings(max_image_pixels=40)) as (client, _):
        h.assert_error(client.post("/v1/predict", json=h.json_request()), 413,
                       "payload_too_large", "limit of 40 pixels")


def test_npy_object_dtype_is_400(client, h) -> None:
    data = h.npy_bytes(np.array([[{"x": 1}]], dtype=object), allow_pickle=True)
    depth = {"encoding": "npy", "data": h.b64(data)}
    h.assert_error(client.post("/v1/predict", json=h.json_request(depth)), 400,
                   "undecodable_image", "Python objects")


def test_npy_float64_is_422(client, h) -> None:
    depth = {"encoding": "npy", "data": h.b64(h.npy_bytes(h.depth_mm().astype(np.float64)))}
    h.assert_error(client.post("/v1/predict", json=h.json_request(depth)), 422,
                   names="dtype must be uint16 or float32")


def test_npy_3d_is_422(client, h) -> None:
    depth = {"encoding": "npy", "data": h.b64(h.npy_bytes(np.zeros((2, 6, 8), np.uint16)))}
    h.assert_error(client.post("/v1/predict", json=h.json_request(depth)), 422, names="2-D")


def test_raw_without_layout_is_422(client, h) -> None:
    depth = {"encoding": "raw", "data": h.b64(b"\x00" * 96)}
    h.assert_error(client.post("/v1/predict", json=h.json_request(depth)), 422,
                   names="encoding 'raw' needs dtype, width, height")


def test_raw_length_mismatch_is_400(client, h) -> None:
    depth = {"encoding": "raw", "data": h.b64(b"\x00" * 95), "dtype": "uint16",
             "width": h.WIDTH, "height": h.HEIGHT}
    h.assert_error(client.post("/v1/predict", json=h.json_request(depth)), 400,
                   names="depth.data: raw data holds 95 bytes")


def test_image_width_must_match_intrinsics(client, h) -> None:
    depth = {"encoding": "png", "data": h.b64(h.png_bytes(h.depth_mm(6, 9)))}
    h.assert_error(client.post("/v1/predict", json=h.json_request(depth)), 422,
                   "invalid_field", "intrinsics.width")


def test_image_height_must_match_intrinsics(client, h) -> None:
    depth = {"encoding": "png", "data": h.b64(h.png_bytes(h.depth_mm(5, 8)))}
    h.assert_error(client.post("/v1/predict", json=h.json_request(depth)), 422,
                   "invalid_field", "intrinsics.height")


def test_mask_of_wrong_size_is_422(client, h) -> None:
    mask = h.b64(h.png_bytes(np.ones((3, 3), np.uint8)))
    h.assert_error(client.post("/v1/predict", json=h.json_request(mask=mask)), 422,
                   names="mask: size 3x3")


def test_mask_bad_base64_is_400(client, h) -> None:
    h.assert_error(client.post("/v1/predict", json=h.json_request(mask="%%%")), 400,
                   names="mask")


def test_unsupported_content_type_is_415(client) -> None:
    response = client.post("/v1/predict", content=b"depth", headers={"Content-Type": "image/png"})
    assert response.status_code == 415
    assert response.json()["error"]["code"] == "unsupported_media_type"


def test_missing_content_type_is_415(client) -> None:
    response = client.post("/v1/predict", content=b"{}")
    assert response.status_code == 415


def test_multipart_without_depth_part_is_422(client, h) -> None:
    response = client.post("/v1/predict", files={"x": ("a", b"")},
                           data={"request": json.dumps({"intrinsics": h.INTRINSICS})})
    assert response.status_code == 422


def test_multipart_missing_depth_file_names_depth(client, h) -> None:
    response = client.post("/v1/predict",
                           data={"request": json.dumps({"intrinsics": h.INTRINSICS})},
                           files={"mask": ("m.png", h.png_bytes(np.ones((6, 8), np.uint8)))})
    h.assert_error(response, 422, names="depth: a file part")


def test_multipart_missing_request_part_names_request(client, h) -> None:
    response = client.post("/v1/predict", files={"depth": ("d.png", h.png_bytes(h.depth_mm()))})
    h.assert_error(response, 422, names="request: a part")


def test_multipart_invalid_options_name_the_field(client, h) -> None:
    options = {"intrinsics": {**h.INTRINSICS, "fy": -3}}
    response = client.post("/v1/predict", files={"depth": ("d.png", h.png_bytes(h.depth_mm()))},
                           data={"request": json.dumps(options)})
    h.assert_error(response, 422, names="intrinsics.fy: Input should be greater than 0")


def test_multipart_depth_in_request_json_is_rejected(client, h) -> None:
    options = {"intrinsics": h.INTRINSICS, "depth": {"encoding": "png", "data": ""}}
    response = client.post("/v1/predict", files={"depth": ("d.png", h.png_bytes(h.depth_mm()))},
                           data={"request": json.dumps(options)})
    h.assert_error(response, 422, names="depth: Extra inputs")


def test_multipart_request_not_json_is_422(client, h) -> None:
    response = client.post("/v1/predict", files={"depth": ("d.png", h.png_bytes(h.depth_mm()))},
                           data={"request": "{nope"})
    h.assert_error(response, 422, names="request: Invalid JSON")


def test_multipart_unknown_file_format_is_400(client, h) -> None:
    response = client.post("/v1/predict", files={"depth": ("d.jpg", b"\xff\xd8\xff\xe0JFIF")},
                           data={"request": json.dumps({"intrinsics": h.INTRINSICS})})
    h.assert_error(response, 400, names="depth: is not a PNG, NPY or TIFF")


def test_multipart_bad_scale_is_422(client, h) -> None:
    response = client.post("/v1/predict", files={"depth": ("d.png", h.png_bytes(h.depth_mm()))},
                           data={"request": json.dumps({"intrinsics": h.INTRINSICS}),
                                 "scale": "-1"})
    h.assert_error(response, 422, names="scale")


def test_multipart_unexpected_part_is_422(client, h) -> None:
    response = client.post("/v1/predict", files={"depth": ("d.png", h.png_bytes(h.depth_mm()))},
                           data={"request": json.dumps({"intrinsics": h.INTRINSICS}),
                                 "colour": "x"})
    h.assert_error(response, 422, names="unexpected part(s) colour")


def test_unknown_route_is_404_with_error_body(client, h) -> None:
    h.assert_error(client.get("/v2/predict"), 404, "not_found")


def test_wrong_method_is_405_with_error_body(client, h) -> None:
    response = client.get("/v1/predict")
    h.assert_error(response, 405, "method_not_allowed")
    assert response.headers["Allow"] == "POST"


def test_server_keeps_answering_after_bad_input(client, h) -> None:
    for data in (b"\x00", b"{", b"[]", b'{"depth": 5}'):
        assert client.post("/v1/predict", content=data,
                           headers={"Content-Type": "application/json"}).status_code == 422
    assert client.get("/healthz").status_code == 200
    assert client.post("/v1/predict", json=h.json_request()).status_code == 200


FUZZ_EXAMPLES = 40


@settings(max_examples=FUZZ_EXAMPLES, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=256), encoding=st.sampled_from(["png", "npy", "raw"]),
       mask=st.one_of(st.none(), st.binary(max_size=64)))
def test_fuzzed_image_bytes_never_give_a_server_error(client, h, data: bytes, encoding: str,
                                                      mask: bytes | None) -> None:
    depth = {"encoding": encoding, "data": h.b64(data) if data else "AA=="}
    if encoding == "raw":
        depth.update(dtype="uint16", width=h.WIDTH, height=h.HEIGHT)
    extra = {"mask": h.b64(mask)} if mask else {}
    response = client.post("/v1/predict", json=h.json_request(depth, **extra))
    assert response.status_code in (200, 400, 413, 422), response.text
    if response.status_code != 200:
        h.assert_error(response, response.status_code)


@settings(max_examples=FUZZ_EXAMPLES, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=256))
def test_fuzzed_multipart_file_never_gives_a_server_error(client, h, data: bytes) -> None:
    response = client.post("/v1/predict", files={"depth": ("depth", data)},
                           data={"request": json.dumps({"intrinsics": h.INTRINSICS})})
    assert response.status_code in (200, 400, 413, 422), response.text


def test_404_and_405_messages_name_the_path(client, h) -> None:
    h.assert_error(client.get("/v1/nothing"), 404, names="/v1/nothing: no such endpoint")
    h.assert_error(client.delete("/v1/models"), 405, names="method DELETE is not allowed")


def test_malformed_multipart_is_400(client, h) -> None:
    response = client.post("/v1/predict", content=b"garbage",
                           headers={"Content-Type": "multipart/form-data"})
    h.assert_error(response, 400, "bad_request", "boundary")
