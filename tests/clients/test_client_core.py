"""The pure core: encoding, request building, response parsing, error mapping, retries."""

from __future__ import annotations

import base64
import email.utils
import io
import json

import httpx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from PIL import Image

from clients import _core, errors
from clients.types import PredictResult, grasp_pose_matrix, quaternion_to_matrix
from service.schemas import Grasp, PredictRequest

INTRINSICS = {"fx": 500.0, "fy": 510.0, "cx": 15.5, "cy": 11.5, "width": 32, "height": 24}
RNG_SEED = 7


def _depth_u16() -> np.ndarray:
    rng = np.random.default_rng(RNG_SEED)
    return rng.integers(0, 65535, size=(24, 32), dtype=np.uint16)


def _response(status: int, *, json_body=None, content: bytes | None = None,
              headers: dict | None = None) -> httpx.Response:
    request = httpx.Request("POST", "http://svc/v1/predict")
    if json_body is not None:
        return httpx.Response(status, json=json_body, headers=headers, request=request)
    return httpx.Response(status, content=content or b"", headers=headers, request=request)


# --------------------------------------------------------------------------- encoding


def test_uint16_depth_defaults_to_png16_that_decodes_to_the_same_array():
    depth = _depth_u16()
    image = _core.encode_depth(depth)
    assert image.encoding == "png"
    raw = base64.b64decode(image.data)
    with Image.open(io.BytesIO(raw)) as png:
        assert png.mode == "I;16"
        np.testing.assert_array_equal(np.asarray(png), depth)
    np.testing.assert_array_equal(_core.decode_depth(image), depth)
    assert image.scale == pytest.approx(0.001)


def test_big_endian_uint16_is_sent_little_endian_with_the_same_values():
    depth = _depth_u16().astype(">u2")
    np.testing.assert_array_equal(_core.decode_depth(_core.encode_depth(depth)), depth)


def test_float32_depth_defaults_to_npy_and_keeps_nan():
    depth = np.linspace(0.3, 1.2, 24 * 32, dtype=np.float32).reshape(24, 32)
    depth[3, 4] = np.nan
    image = _core.encode_depth(depth)
    assert image.encoding == "npy" and image.scale == 1.0
    decoded = _core.decode_depth(image)
    assert decoded.dtype == np.float32
    np.testing.assert_array_equal(decoded, depth)


def test_float_depth_with_a_scale_is_converted_to_metres():
    depth_mm = np.full((4, 5), 750.0)
    decoded = _core.decode_depth(_core.encode_depth(depth_mm, scale=0.001))
    np.testing.assert_allclose(decoded, 0.75, rtol=1e-6)


def test_npy_encoding_of_uint16_decodes_without_pickle():
    depth = _depth_u16()
    image = _core.encode_depth(depth, encoding="npy", scale=0.0001)
    data = base64.b64decode(image.data)
    np.testing.assert_array_equal(np.load(io.BytesIO(data), allow_pickle=False), depth)
    assert image.scale == pytest.approx(0.0001)


def test_raw_encoding_carries_dtype_and_size():
    depth = _depth_u16()
    image = _core.encode_depth(depth, encoding="raw")
    assert (image.dtype, image.width, image.height) == ("uint16", 32, 24)
    np.testing.assert_array_equal(_core.decode_depth(image), depth)


@settings(max_examples=25, deadline=None)
@given(hnp.arrays(np.uint16, hnp.array_shapes(min_dims=2, max_dims=2, min_side=1, max_side=9)),
       st.sampled_from(["png", "npy", "raw"]))
def test_every_encoding_round_trips_any_uint16_image(depth, encoding):
    np.testing.assert_array_equal(
        _core.decode_depth(_core.encode_depth(depth, encoding=encoding)), depth)


_FLOAT_DEPTH = np.linspace(0.2, 2.0, 24 * 32, dtype=np.float32).reshape(24, 32)


@pytest.mark.parametrize("depth, encoding", [
    (_depth_u16(), "png"), (_depth_u16(), "npy"), (_depth_u16(), "raw"),
    (_FLOAT_DEPTH, "npy"), (_FLOAT_DEPTH, "raw"),
], ids=["uint16-png", "uint16-npy", "uint16-raw", "float32-npy", "float32-raw"])
def test_the_service_decoder_reads_what_the_client_encodes(depth, encoding):
    from service.codecs.depth import decode_depth as service_decode

    image = _core.encode_depth(depth, encoding=encoding)
    decoded = service_decode(base64.b64decode(image.data), image.encoding, max_pixels=10_000,
                             dtype=image.dtype, width=image.width, height=image.height)
    np.testing.assert_array_equal(decoded, depth)


def test_integer_depth_that_fits_16_bits_is_accepted_and_larger_is_refused():
    fits = np.full((3, 3), 1234, dtype=np.int32)
    np.testing.assert_array_equal(_core.decode_depth(_core.encode_depth(fits)), fits)
    with pytest.raises(ValueError, match="uint16"):
        _core.encode_depth(np.full((3, 3), 70000, dtype=np.int32))


@pytest.mark.parametrize("depth, match", [
    (np.zeros((2, 3, 4), np.uint16), "2-D"),
    (np.zeros((0, 3), np.uint16), "empty"),
])
def test_malformed_depth_arrays_are_refused(depth, match):
    with pytest.raises(ValueError, match=match):
        _core.encode_depth(depth)


def test_png_is_refused_for_float_depth():
    with pytest.raises(ValueError, match="PNG"):
        _core.encode_depth(np.ones((3, 3), np.float32), encoding="png")


def test_bool_depth_is_refused():
    with pytest.raises(TypeError):
        _core.encode_depth(np.ones((3, 3), bool))


def test_mask_is_sent_as_16_bit_png_that_the_service_decoder_reads():
    from service.codecs.depth import decode_mask

    mask = np.zeros((24, 32), bool)
    mask[5:9, 10:20] = True
    data = base64.b64decode(_core.encode_mask(mask, (24, 32)))
    np.testing.assert_array_equal(decode_mask(data, (24, 32), max_pixels=10_000), mask)


def test_mask_of_another_size_is_refused():
    with pytest.raises(ValueError, match="mask shape"):
        _core.encode_mask(np.ones((3, 3)), (24, 32))


# --------------------------------------------------------------------------- request building


def test_request_carries_every_option_in_the_wire_layout():
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.2, 0.9]
    request = _core.build_predict_request(
        _depth_u16(), INTRINSICS, T, top_k=7, policy="analytic", model="m1",
        mask=np.ones((24, 32), bool), workspace=([-1, -1, 0], [1, 1, 2]),
        depth_range=(0.2, 1.5), min_separation=0.03,
        exclude=[([0.1, 0.2, 0.3], 0.02), {"position": [0, 0, 1], "radius": 0.05}],
        max_approach_angle_deg=40.0, approach_axis=np.array([0, 0, -1.0]), cup_radius=0.015,
    )
    body = json.loads(_core.serialize_request(request))
    assert body["camera_to_base"] == T.tolist()
    assert body["top_k"] == 7 and body["policy"] == "analytic" and body["model"] == "m1"
    assert body["workspace"] == {"min": [-1.0, -1.0, 0.0], "max": [1.0, 1.0, 2.0]}
    assert body["depth_range"] == [0.2, 1.5]
    assert body["exclude"] == [{"position": [0.1, 0.2, 0.3], "radius": 0.02},
                               {"position": [0.0, 0.0, 1.0], "radius": 0.05}]
    assert body["approach_axis"] == [0.0, 0.0, -1.0]
    assert body["cup_radius"] == 0.015 and body["max_approach_angle_deg"] == 40.0
    assert isinstance(body["mask"], str)
    # The body is exactly what the server-side schema accepts (it forbids extras).
    assert PredictRequest.model_validate(body).intrinsics.fx == 500.0


def test_unset_options_are_left_out_for_the_server_defaults():
    request = _core.build_predict_request(_depth_u16(), INTRINSICS)
    body = json.loads(_core.serialize_request(request))
    for name in ("policy", "model", "mask", "workspace", "depth_range", "min_separation",
                 "max_approach_angle_deg", "approach_axis", "cup_radius"):
        assert name not in body
    assert body["camera_to_base"] == np.eye(4).tolist()


def test_intrinsics_size_must_match_the_depth_image():
    with pytest.raises(ValueError, match="32x24"):
        _core.build_predict_request(np.zeros((24, 31), np.uint16), INTRINSICS)


@pytest.mark.parametrize("T", [np.eye(3), np.full((4, 4), np.nan)])
def test_camera_to_base_must_be_a_finite_4x4(T):
    with pytest.raises(ValueError, match="camera_to_base"):
        _core.build_predict_request(_depth_u16(), INTRINSICS, T)


def test_schema_violations_are_caught_before_sending():
    with pytest.raises(ValueError, match="top_k"):
        _core.build_predict_request(_depth_u16(), INTRINSICS, top_k=0)
    with pytest.raises(ValueError, match="fx"):
        _core.build_predict_request(_depth_u16(), {**INTRINSICS, "fx": -1.0})


def test_headers_carry_bearer_key_and_request_id():
    headers = _core.build_headers(api_key="s3cret", request_id="abc-1", extra={"X-Robot": "r2"})
    assert headers["Authorization"] == "Bearer s3cret"
    assert headers["X-Request-ID"] == "abc-1"
    assert headers["X-Robot"] == "r2"
    assert "Authorization" not in _core.build_headers()


def test_config_reads_url_and_key_from_the_environment_when_unset():
    env = {_core.BASE_URL_ENV: "http://robot-pc:9000/", _core.API_KEY_ENV: "k"}
    config = _core.ClientConfig.resolve(None, None, 3.0, None, None, env)
    assert config.base_url == "http://robot-pc:9000" and config.api_key == "k"
    explicit = _core.ClientConfig.resolve("http://other", "x", 3.0, None, None, env)
    assert explicit.base_url == "http://other" and explicit.api_key == "x"


# --------------------------------------------------------------------------- response parsing


def _grasp(rank=0, score=0.8, **extra) -> dict:
    return {"rank": rank, "score": score, "position": [0.1, 0.2, 0.3], "approach": [0, 0, 1],
            "normal": [0, 0, -1], "quaternion": [0, 0, 0, 1], "pixel": [3, 4], **extra}


def _predict_body(grasps, **extra) -> dict:
    return {"grasps": grasps, "frame": "base", "request_id": "r-9", "timings_ms": {"total": 2.0},
            "model": {"name": "m", "version": "1", "sha256": "ab", "future": 1}, **extra}


def test_response_parsing_tolerates_unknown_fields():
    body = _predict_body([_grasp(suction_force_n=12.0)], brand_new={"x": 1}, warnings=["w"])
    result = _core.parse_predict_response(_response(200, json_body=body))
    assert isinstance(result, PredictResult)
    assert result.frame == "base" and result.request_id == "r-9" and result.warnings == ["w"]
    assert result.best is not None and result.best.score == 0.8


def test_numpy_accessors_stack_grasps_in_rank_order():
    body = _predict_body([_grasp(0, 0.9), {**_grasp(1, 0.5), "position": [1, 2, 3]}])
    result = _core.parse_predict_response(_response(200, json_body=body))
    assert result.positions.shape == (2, 3) and result.positions[1].tolist() == [1, 2, 3]
    assert result.scores.tolist() == [0.9, 0.5]
    assert result.quaternions.shape == (2, 4) and result.pixels.shape == (2, 2)
    assert result.poses().shape == (2, 4, 4)


def test_empty_result_has_empty_arrays_of_the_right_width():
    result = _core.parse_predict_response(_response(200, json_body=_predict_body([])))
    assert result.best is None and len(result) == 0
    assert result.positions.shape == (0, 3) and result.quaternions.shape == (0, 4)


def test_malformed_success_body_raises_response_error():
    with pytest.raises(errors.APIResponseError, match="PredictResponse"):
        _core.parse_predict_response(_response(200, json_body={"grasps": "nope"}))


def test_pose_matrix_z_axis_is_the_rotated_tool_axis():
    half = np.sqrt(0.5)
    grasp = Grasp(rank=0, score=1, position=[1, 2, 3], approach=[1, 0, 0], normal=[-1, 0, 0],
                  quaternion=[0, half, 0, half], pixel=[0, 0])
    pose = grasp_pose_matrix(grasp)
    np.testing.assert_allclose(pose[:3, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(pose[:3, 3], [1, 2, 3])
    R = quaternion_to_matrix(np.array([0.1, 0.2, 0.3, 0.9]))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


# --------------------------------------------------------------------------- error mapping


@pytest.mark.parametrize("status, cls", [
    (400, errors.BadRequestError), (401, errors.AuthenticationError),
    (403, errors.PermissionDeniedError), (404, errors.NotFoundError),
    (408, errors.RequestTimeoutError), (413, errors.PayloadTooLargeError),
    (415, errors.UnsupportedMediaTypeError), (422, errors.ValidationError),
    (429, errors.RateLimitError), (500, errors.ServerError),
    (502, errors.ServerError), (503, errors.ServiceUnavailableError), (418, errors.APIError),
])
def test_status_maps_to_its_exception_with_the_error_body(status, cls):
    body = {"error": {"code": "some_code", "message": "intrinsics.fx: must be > 0",
                      "request_id": "rid-1"}}
    exc = _core.error_from_response(_response(status, json_body=body))
    assert type(exc) is cls
    assert (exc.status_code, exc.code, exc.request_id) == (status, "some_code", "rid-1")
    assert "intrinsics.fx" in exc.message and "intrinsics.fx" in str(exc)


def test_service_unavailable_is_a_server_error_and_all_are_client_errors():
    assert issubclass(errors.ServiceUnavailableError, errors.ServerError)
    assert issubclass(errors.APITimeoutError, errors.APIConnectionError)
    for cls in (*errors.STATUS_ERRORS.values(), errors.APIConnectionError):
        assert issubclass(cls, errors.GraspClientError)


def test_non_json_error_body_falls_back_to_its_text_and_the_header_request_id():
    exc = _core.error_from_response(_response(
        502, content=b"<html>Bad Gateway from the proxy</html>", headers={"X-Request-ID": "h-1"}))
    assert isinstance(exc, errors.ServerError)
    assert exc.code == "http_502" and "Bad Gateway" in exc.message and exc.request_id == "h-1"


def test_empty_error_body_uses_the_reason_phrase():
    exc = _core.error_from_response(_response(413))
    assert exc.code == "http_413" and exc.message == "Request Entity Too Large"


def test_fastapi_default_detail_body_names_the_field():
    detail = {"detail": [{"loc": ["body", "intrinsics", "fx"], "msg": "Input should be > 0"}]}
    exc = _core.error_from_response(_response(422, json_body=detail))
    assert isinstance(exc, errors.ValidationError) and "intrinsics.fx" in exc.message


def test_error_carries_retry_after():
    exc = _core.error_from_response(_response(
        429, json_body={"error": {"code": "rate", "message": "slow", "request_id": "r"}},
        headers={"Retry-After": "3"}))
    assert isinstance(exc, errors.RateLimitError) and exc.retry_after_s == 3.0


def test_timeouts_become_api_timeout_errors():
    timeout = _core.connection_error(httpx.ReadTimeout("slow"), "u")
    assert isinstance(timeout, errors.APITimeoutError)
    other = _core.connection_error(httpx.ConnectError("refused"), "http://svc")
    assert type(other) is errors.APIConnectionError and "http://svc" in str(other)


# --------------------------------------------------------------------------- retries


def test_retry_after_parses_seconds_and_http_dates():
    assert _core.parse_retry_after("2") == 2.0
    assert _core.parse_retry_after(" 0.5 ") == 0.5
    assert _core.parse_retry_after("-4") == 0.0
    when = email.utils.formatdate(1_000_030.0, usegmt=True)
    assert _core.parse_retry_after(when, now_epoch_s=1_000_000.0) == pytest.approx(30.0)
    assert _core.parse_retry_after("soon") is None
    assert _core.parse_retry_after(None) is None


def test_backoff_grows_geometrically_within_the_jitter_band_and_is_capped():
    policy = _core.RetryPolicy(initial_backoff_s=1.0, backoff_multiplier=2.0, max_backoff_s=5.0,
                               jitter_fraction=0.25)
    rng = np.random.default_rng(RNG_SEED)
    for retry, nominal in [(1, 1.0), (2, 2.0), (3, 4.0), (4, 5.0), (9, 5.0)]:
        delays = [policy.backoff_s(retry, rng) for _ in range(50)]
        assert all(0.75 * nominal <= d <= nominal for d in delays)
        assert max(delays) - min(delays) > 0  # jittered, not constant


def test_backoff_jitter_is_reproducible_from_the_generator():
    policy = _core.RetryPolicy()
    a = [policy.backoff_s(n, np.random.default_rng(1)) for n in (1, 2, 3)]
    b = [policy.backoff_s(n, np.random.default_rng(1)) for n in (1, 2, 3)]
    assert a == b


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _state(policy=None, clock=None) -> _core.RetryState:
    state = _core.RetryState(policy or _core.RetryPolicy(), np.random.default_rng(RNG_SEED),
                             clock or FakeClock())
    state.start_attempt()
    return state


@pytest.mark.parametrize("status", [400, 401, 403, 404, 413, 415, 422, 500, 501, 502])
def test_other_statuses_are_never_retried(status):
    assert _state().delay_after_response(_response(status)) is None


@pytest.mark.parametrize("status", [408, 429, 503])
def test_retryable_statuses_are_retried_with_backoff(status):
    delay = _state().delay_after_response(_response(status))
    assert delay is not None and 0 < delay <= _core.RetryPolicy().initial_backoff_s


def test_retry_after_replaces_the_backoff_and_is_capped():
    policy = _core.RetryPolicy(max_retry_after_s=10.0)
    assert _state(policy).delay_after_response(
        _response(503, headers={"Retry-After": "4"})) == 4.0
    assert _state(policy).delay_after_response(
        _response(429, headers={"Retry-After": "3600"})) == 10.0


def test_no_retry_after_the_last_attempt():
    state = _state(_core.RetryPolicy(max_attempts=2))
    assert state.delay_after_response(_response(503)) is not None
    state.start_attempt()
    assert state.delay_after_response(_response(503)) is None


def test_no_retry_that_would_end_past_the_overall_timeout():
    clock = FakeClock()
    state = _state(_core.RetryPolicy(max_attempts=10, total_timeout_s=5.0), clock)
    clock.now = 3.0
    assert state.delay_after_response(_response(503, headers={"Retry-After": "1"})) == 1.0
    assert state.delay_after_response(_response(503, headers={"Retry-After": "2.5"})) is None


def test_attempt_timeout_is_cut_to_the_time_left():
    clock = FakeClock()
    state = _state(_core.RetryPolicy(total_timeout_s=10.0), clock)
    clock.now = 7.0
    cut = state.attempt_timeout(httpx.Timeout(30.0, connect=2.0))
    assert (cut.connect, cut.read, cut.write, cut.pool) == (2.0, 3.0, 3.0, 3.0)
    unlimited = _state(_core.RetryPolicy(total_timeout_s=None))
    assert unlimited.attempt_timeout(httpx.Timeout(30.0)).read == 30.0


@pytest.mark.parametrize("exc, retried", [
    (httpx.ConnectError("refused"), True),
    (httpx.ReadError("reset"), True),
    (httpx.ReadTimeout("slow"), True),
    (httpx.RemoteProtocolError("dropped"), True),
    (httpx.UnsupportedProtocol("ftp"), False),
    (httpx.LocalProtocolError("bad header"), False),
])
def test_only_connection_failures_are_retried(exc, retried):
    assert (_state().delay_after_exception(exc) is not None) is retried


def test_connection_retries_can_be_disabled():
    policy = _core.RetryPolicy(retry_on_connection_errors=False)
    assert _state(policy).delay_after_exception(httpx.ConnectError("x")) is None


@pytest.mark.parametrize("kwargs", [{"max_attempts": 0}, {"jitter_fraction": 1.5},
                                    {"backoff_multiplier": 0.5}, {"total_timeout_s": 0}])
def test_retry_policy_rejects_nonsense(kwargs):
    with pytest.raises(ValueError):
        _core.RetryPolicy(**kwargs)

