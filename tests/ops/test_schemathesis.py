"""Property-based fuzzing of the HTTP API against its own OpenAPI document.

Schemathesis reads ``/openapi.json`` from the real app (in process, through ASGI, with
the lifespan run, the real analytic policy loaded, and the bundled learned model when
the checkout has one) and
generates requests for every operation: schema-valid ones and, in its coverage phase,
boundary and invalid ones.
Every response is checked for server errors and against the document (status codes,
content types, headers, response schemas). Bounded: ``MAX_EXAMPLES`` fuzzed examples
per operation, plus the coverage phase's deterministic cases, counted below.
"""

from __future__ import annotations

import base64
import io
import os
from collections import Counter

import numpy as np
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from PIL import Image
from schemathesis.checks import not_a_server_error
from schemathesis.config import SchemathesisConfig

from service.api import app as app_module
from service.models import bundled_model_dir
from service.settings import Settings

pytestmark = pytest.mark.slow

#: Fuzzed (Hypothesis) examples per operation.
MAX_EXAMPLES = 40
#: Fixed, and no example database, so every run sends the same requests and a CI
#: failure reproduces; set SUCTION_GRASP_FUZZ_SEED to explore other inputs.
SEED = int(os.environ.get("SUCTION_GRASP_FUZZ_SEED", "20261214"))
#: Statuses the API documents for schema-valid requests it still refuses: the schema
#: cannot say that base64 must decode to an image, or that the image must match the
#: intrinsics (400, 422), nor the configured size limits (413).
#: Feedback may name a request id that was never answered (404) or contradict an
#: outcome already recorded (409), which no schema can express either.
SEMANTIC_REJECTIONS = ["400", "404", "409", "413", "422"]

#: The learned model to fuzz with: SUCTION_GRASP_FUZZ_MODEL_DIR, else the bundled
#: default model when this checkout has one (what the image serves), else none.
MODEL_DIR = os.environ.get("SUCTION_GRASP_FUZZ_MODEL_DIR") or bundled_model_dir()
#: The one 503 a sequential fuzz may meet: the request asked for the learned policy
#: and no learned model is loaded (API.md: "503 while no model is loaded").
CODE_MODEL_UNAVAILABLE = "model_unavailable"

CONFIG = SchemathesisConfig.from_dict(
    {
        "seed": SEED,
        "generation": {"max-examples": MAX_EXAMPLES, "database": "none"},
        "phases": {"stateful": {"enabled": False}},
        "checks": {
            "positive_data_acceptance": {
                # 503 only for the unloaded learned model, which the 5xx check pins down.
                "expected-statuses": ["2xx", "401", *SEMANTIC_REJECTIONS, "503"],
            },
        },
    }
)

#: Examples actually sent, by operation label; read by the last test.
SENT: Counter[str] = Counter()
STATUSES: Counter[int] = Counter()
#: 503s for the learned policy while no learned model is loaded.
UNLOADED_MODEL_503: Counter[str] = Counter()
#: Statuses of the auth-on run.
AUTH_STATUSES: Counter[int] = Counter()
#: 200 answers of the decodable run, with and without grasps.
DECODABLE_OK: Counter[str] = Counter()


def _requested_policy(case) -> object:
    """The ``policy`` field of a predict body, JSON or multipart; None if unreadable."""
    body = case.body if isinstance(case.body, dict) else {}
    options = body.get("request", body)
    return options.get("policy") if isinstance(options, dict) else None


def no_server_error(ctx, response, case) -> None:
    """No 5xx at all, but for 503 ``model_unavailable`` to a request for the learned
    policy when none is loaded (with Retry-After and the error body)."""
    if response.status_code < 500:
        return None
    if MODEL_DIR is None and response.status_code == 503:
        error = response.json().get("error", {})
        if (error.get("code") == CODE_MODEL_UNAVAILABLE and _requested_policy(case) == "learned"
                and "retry-after" in {k.lower() for k in response.headers}):
            UNLOADED_MODEL_503[case.operation.label] += 1
            return None
    raise AssertionError(f"server error {response.status_code}: {response.text[:1000]}")


#: Fuzzed examples of the second run, whose depth images decode (see below).
MAX_DECODABLE_EXAMPLES = 150
#: Image sizes of that run, pixels: small, so the real policy answers in milliseconds.
IMAGE_SIDE_PX = (4, 48)
#: Millimetre depths of that run's pixels (0 = no reading).
DEPTH_MM = (0, 3000)
#: Camera poses of that run's plausible requests: identity (camera frame), and a
#: camera 0.6 m above the table looking straight down (base +z up).
PLAUSIBLE_POSES = (
    [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
    [[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.6], [0.0, 0.0, 0.0, 1.0]],
)
#: Largest component magnitude for which the sum of three squares is finite in float64.
MAX_SQUARABLE = 1e153
DECODABLE_CONFIG = SchemathesisConfig.from_dict(
    {
        "seed": SEED,
        "generation": {"max-examples": MAX_DECODABLE_EXAMPLES, "mode": "positive",
                       "database": "none"},
        "phases": {
            "examples": {"enabled": False},
            "coverage": {"enabled": False},
            "stateful": {"enabled": False},
        },
        "checks": {
            "positive_data_acceptance": {
                "expected-statuses": ["2xx", *SEMANTIC_REJECTIONS, "503"],
            },
        },
    }
)


def _app():
    # Production limits, auth off (as on a lab bench); the real analytic policy, and
    # the learned one when MODEL_DIR names a bundle.
    return app_module.create_app(
        Settings(auth_enabled=False, log_level="WARNING", model_dir=MODEL_DIR)
    )


# Built at collection: schemathesis' fixture-based (lazy) loader does not run on pytest 9.
APP = _app()
schema = schemathesis.openapi.from_asgi("/openapi.json", APP, config=CONFIG)
decodable_schema = schemathesis.openapi.from_asgi(
    "/openapi.json", APP, config=DECODABLE_CONFIG
).include(path="/v1/predict", method="POST")


#: The production configuration (docker/k8s/configmap.yaml) has authentication on:
#: a third run fuzzes that app with a valid key on every request.
API_KEY = "fuzzing-key-0123456789abcdef"
MAX_AUTH_EXAMPLES = 20
AUTH_CONFIG = SchemathesisConfig.from_dict(
    {
        "seed": SEED,
        "generation": {"max-examples": MAX_AUTH_EXAMPLES, "database": "none"},
        "phases": {"coverage": {"enabled": False}, "stateful": {"enabled": False}},
        "auth": {"openapi": {"bearerAuth": {"bearer": API_KEY},
                             "apiKeyHeader": {"api_key": API_KEY}}},
        "checks": {
            "positive_data_acceptance": {
                "expected-statuses": ["2xx", *SEMANTIC_REJECTIONS, "503"],
            },
        },
    }
)
AUTH_APP = app_module.create_app(
    Settings(auth_enabled=True, api_keys=[API_KEY], log_level="WARNING", model_dir=MODEL_DIR)
)
auth_schema = schemathesis.openapi.from_asgi("/openapi.json", AUTH_APP, config=AUTH_CONFIG)


def _png_b64(depth_mm: np.ndarray) -> str:
    buffer = io.BytesIO()
    Image.fromarray(depth_mm).save(buffer, format="PNG")
    return base64.b64encode(buffer.getvalue()).decode("ascii")


def _normable(vector: list[float]) -> bool:
    """Whether the squared Euclidean norm of a 3-vector is finite in float64."""
    return max(abs(v) for v in vector) < MAX_SQUARABLE


@st.composite
def _decodable_depth(draw, body: dict) -> dict:
    """``body`` with a depth image that decodes and intrinsics of its size.

    Everything else the schema let Hypothesis draw (ROI, workspace, exclude regions,
    top_k, cup radius, ...) stays, so the real policy runs on fuzzed options. Focal
    lengths and the extrinsics are either the drawn ones (mostly refused, 422) or
    plausible ones, so that a good share of requests reaches the predictor.
    """
    height = draw(st.integers(*IMAGE_SIDE_PX))
    width = draw(st.integers(*IMAGE_SIDE_PX))
    depth_mm = draw(arrays(np.uint16, (height, width), elements=st.integers(*DEPTH_MM)))
    intrinsics = dict(body["intrinsics"], width=width, height=height)
    fuzzed = dict(body, depth={"encoding": "png", "data": _png_b64(depth_mm), "scale": 0.001},
                  intrinsics=intrinsics)
    if draw(st.integers(0, 3)):  # three in four: a plausible camera
        focal_px = draw(st.floats(width / 4, width * 4))
        intrinsics.update(fx=focal_px, fy=focal_px, cx=(width - 1) / 2, cy=(height - 1) / 2,
                          skew=0.0)
        fuzzed["camera_to_base"] = draw(st.sampled_from(PLAUSIBLE_POSES))
        for name in ("workspace", "depth_range"):
            if draw(st.booleans()):
                fuzzed.pop(name, None)
    # A known defect, pinned by test_far_exclude_region_is_not_a_server_error, is kept
    # out of this run so that it can look for others: exclude positions whose squared
    # distance overflows float64.
    fuzzed["exclude"] = [
        region if _normable(region["position"]) else dict(region, position=[0.0, 0.0, 0.0])
        for region in fuzzed.get("exclude", [])
    ]
    if "mask" in fuzzed and draw(st.booleans()):
        mask = draw(arrays(np.uint8, (height, width), elements=st.sampled_from([0, 255])))
        fuzzed["mask"] = _png_b64(mask)
    return fuzzed


@decodable_schema.hook
def flatmap_body(context, body):
    if isinstance(body, dict) and isinstance(body.get("intrinsics"), dict) and "depth" in body:
        return _decodable_depth(body)
    return st.just(body)


#: Hypothesis settings of every fuzzing run: no deadline (a predict takes tens of ms),
#: and the health checks that large image bodies and schema filtering trip are off.
FUZZ_SETTINGS = settings(
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                           HealthCheck.data_too_large],
)


def _call_and_count(case, tag: str = ""):
    """Send ``case``, validate the answer against the schema (no 5xx allowed), and count
    it under ``tag`` + the operation's label and its status."""
    response = case.call_and_validate(
        excluded_checks=[not_a_server_error], additional_checks=[no_server_error]
    )
    SENT[tag + case.operation.label] += 1
    STATUSES[response.status_code] += 1
    return response


@schema.parametrize()
@FUZZ_SETTINGS
def test_api_conforms_to_its_schema(case):
    _call_and_count(case)


@decodable_schema.parametrize()
@FUZZ_SETTINGS
def test_predict_with_decodable_images_conforms_to_its_schema(case):
    response = _call_and_count(case, "decodable ")
    if response.status_code == 200:
        DECODABLE_OK.update(["200", "with grasps" if response.json()["grasps"] else "empty"])


@auth_schema.parametrize()
@FUZZ_SETTINGS
def test_api_with_auth_on_conforms_to_its_schema(case):
    response = _call_and_count(case, "auth ")
    AUTH_STATUSES[response.status_code] += 1


def test_every_operation_was_fuzzed():
    print(f"\nexamples per operation: {dict(SENT)}; total {sum(SENT.values())}; "
          f"statuses {dict(sorted(STATUSES.items()))}; "
          f"503 for the unloaded learned model: {dict(UNLOADED_MODEL_503)}; "
          f"decodable predict answers: {dict(DECODABLE_OK)}; "
          f"auth-on statuses: {dict(sorted(AUTH_STATUSES.items()))}")
    labels = {result.ok().label for result in schema.get_all_operations()}
    assert labels and labels <= set(SENT), f"not fuzzed: {labels - set(SENT)}"
    assert {f"auth {label}" for label in labels} <= set(SENT)
    # The key was sent and accepted: the auth-on run reached the routes.
    assert AUTH_STATUSES[200] >= 1 and AUTH_STATUSES[401] == 0, AUTH_STATUSES
    # The decodable run must reach the predictor and get answers validated.
    assert DECODABLE_OK["200"] >= 1
    server_errors = sum(n for status, n in STATUSES.items() if status >= 500)
    assert server_errors == sum(UNLOADED_MODEL_503.values())


def test_huge_approach_axis_is_not_a_server_error(asgi_responses):
    # Found by the decodable fuzz run (the norm of such an axis overflowed float64).
    body = dict(_plane_request(), approach_axis=[1e-300, 1.7e19, -1.7976931348623157e308],
                max_approach_angle_deg=30.0)
    (response,) = asgi_responses(_app(), [("POST", "/v1/predict", {"json": body})])
    assert response.status_code < 500, response.text


def test_far_exclude_region_is_not_a_server_error(asgi_responses):
    # Found by the decodable fuzz run: squaring distances to a centre near 1e200 overflowed.
    body = dict(_plane_request(), exclude=[{"position": [2.3e217, 0.0, 0.0], "radius": 1.0}])
    (response,) = asgi_responses(_app(), [("POST", "/v1/predict", {"json": body})])
    assert response.status_code < 500, response.text


def _plane_request() -> dict:
    """A predict body whose depth is a plane 0.8 m in front of the camera."""
    depth_mm = np.full((24, 32), 800, dtype=np.uint16)
    return {
        "depth": {"encoding": "png", "data": _png_b64(depth_mm)},
        "intrinsics": {"fx": 30.0, "fy": 30.0, "cx": 15.5, "cy": 11.5, "width": 32,
                       "height": 24},
        "policy": "analytic",
    }


def test_plane_request_is_answered(asgi_responses):
    # The two tests above fail for their defect alone, not for a bad request.
    (response,) = asgi_responses(_app(), [("POST", "/v1/predict", {"json": _plane_request()})])
    assert response.status_code == 200, response.text
