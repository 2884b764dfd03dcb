"""Shared helpers of the HTTP-layer tests: encoders, request builders, app doubles.

Tests of HTTP behaviour (errors, limits, auth, metrics) run the real app with a
*probe predictor*: a small, real computation over the decoded depth (the grasp is the
nearest valid pixel, ``num_points`` counts valid pixels), so what the route decoded is
visible in the answer. End-to-end tests with the real ``Predictor`` live in
``test_predict_e2e.py``.
"""

from __future__ import annotations

import base64
import io
import threading
import warnings
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from PIL import Image
from starlette.exceptions import StarletteDeprecationWarning

with warnings.catch_warnings():
    # Starlette 1.0 deprecates its TestClient over plain httpx (it wants httpx2) at
    # import time; the client still works and this suite does not depend on httpx2.
    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from fastapi.testclient import TestClient

from service.api import create_app
from service.api.registry import LoadedModel
from service.schemas import ModelCard
from service.settings import Settings
from service.types import GraspResult, ModelIdentity, Prediction, PredictParams

WIDTH = 8
HEIGHT = 6
INTRINSICS = {"fx": 10.0, "fy": 10.0, "cx": 3.5, "cy": 2.5, "width": WIDTH, "height": HEIGHT}
ANALYTIC_ID = ModelIdentity("analytic", "test", "a" * 64)
LEARNED_ID = ModelIdentity("probe-net", "1.2.3", "b" * 64)
API_KEY = "k" * 24
OTHER_KEY = "z" * 24


def depth_mm(height: int = HEIGHT, width: int = WIDTH) -> np.ndarray:
    """(H, W) uint16 millimetres with zeros (no reading) and one nearest pixel."""
    depth = np.full((height, width), 800, dtype=np.uint16)
    depth[0, :2] = 0
    depth[height // 2, width // 2 + 1] = 600
    return depth


def png_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG")
    return buffer.getvalue()


def tiff_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="TIFF")
    return buffer.getvalue()


def npy_bytes(array: np.ndarray, allow_pickle: bool = False) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=allow_pickle)
    return buffer.getvalue()


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def json_request(depth: dict[str, Any] | None = None, **options: Any) -> dict[str, Any]:
    """A valid JSON predict body (PNG depth by default), with ``options`` merged in."""
    body: dict[str, Any] = {
        "depth": depth or {"encoding": "png", "data": b64(png_bytes(depth_mm()))},
        "intrinsics": dict(INTRINSICS),
    }
    body.update(options)
    return body


def assert_error(response: Any, status: int, code: str | None = None,
                 names: str | None = None) -> dict[str, Any]:
    """Assert the fixed error body; ``names`` must appear in the message."""
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error"}, body
    error = body["error"]
    assert set(error) == {"code", "message", "request_id"}, error
    assert error["request_id"] == response.headers["X-Request-ID"]
    if code is not None:
        assert error["code"] == code, error
    if names is not None:
        assert names in error["message"], error["message"]
    return error


class ProbePolicy:
    """Stands for a policy in the registry; the probe predictor does the work."""

    def __init__(self, identity: ModelIdentity) -> None:
        self.identity = identity


class ProbePredictor:
    """A predictor double that computes its answer from the decoded depth.

    ``gate``, when set, blocks each call until it is set (backpressure tests);
    ``fail`` makes calls raise, ``calls`` records every call's params.
    """

    def __init__(self, policies: Mapping[str, Any], default_policy: str) -> None:
        self.policies = dict(policies)
        self.default_policy = default_policy
        self.calls: list[PredictParams] = []
        self.gate: threading.Event | None = None
        self.fail: Callable[[], Exception] | None = None
        self.started = threading.Semaphore(0)

    def predict(self, depth_m: np.ndarray, intrinsics: Any, T_base_cam: np.ndarray,
                params: PredictParams) -> Prediction:
        self.calls.append(params)
        self.started.release()
        if self.gate is not None:
            self.gate.wait(timeout=30)
        if self.fail is not None:
            raise self.fail()
        policy = params.policy or self.default_policy
        valid = np.isfinite(depth_m)
        if params.mask is not None:
            valid &= params.mask
        grasps = []
        if valid.any():
            masked = np.where(valid, depth_m, np.inf)
            v, u = np.unravel_index(int(np.argmin(masked)), depth_m.shape)
            z = float(depth_m[v, u])
            position = np.array([(u - intrinsics.cx) / intrinsics.fx * z,
                                 (v - intrinsics.cy) / intrinsics.fy * z, z])
            grasps.append(GraspResult(
                rank=0, score=0.5, position_m=position,
                approach=np.array([0.0, 0.0, 1.0]), normal=np.array([0.0, 0.0, -1.0]),
                quaternion_xyzw=np.array([0.0, 0.0, 0.0, 1.0]),
                pixel_uv=np.array([float(u), float(v)]),
                pregrasp_position_m=position - np.array([0.0, 0.0, 0.05]),
            ))
        return Prediction(
            grasps=grasps[: params.top_k], frame="camera", policy=policy,
            model=self.policies[policy].identity, num_points=int(valid.sum()),
            timings_ms={"backproject": 0.1, "inference": 0.2},
            warnings=[] if grasps else ["no valid depth"],
        )


class ProbeStack:
    """Factories for ``create_app`` that record the predictors they build."""

    def __init__(self) -> None:
        self.predictors: list[ProbePredictor] = []

    def analytic(self) -> ProbePolicy:
        return ProbePolicy(ANALYTIC_ID)

    def predictor(self, policies: Mapping[str, Any], default_policy: str) -> ProbePredictor:
        predictor = ProbePredictor(policies, default_policy)
        self.predictors.append(predictor)
        return predictor

    def each(self, **changes: Any) -> None:
        """Set attributes on every predictor built (they share the policies)."""
        for predictor in self.predictors:
            for name, value in changes.items():
                setattr(predictor, name, value)


def probe_model_loader(directory: Any) -> LoadedModel:
    """A model loader that 'loads' any directory as the probe learned model."""
    card = ModelCard(name=LEARNED_ID.name, version=LEARNED_ID.version, sha256=LEARNED_ID.sha256,
                     policy="learned", num_points=1024, metrics={"top1_success": 0.9})
    return LoadedModel(policy=ProbePolicy(LEARNED_ID), card=card)


@contextmanager
def probe_client(settings: Settings | None = None, *, stack: ProbeStack | None = None,
                 model_loader: Callable[[Any], LoadedModel] = probe_model_loader,
                 **client_options: Any) -> Iterator[tuple[TestClient, ProbeStack]]:
    """A TestClient (lifespan run) over the real app with the probe predictor."""
    stack = stack or ProbeStack()
    app = create_app(settings or Settings(), model_loader=model_loader,
                     analytic_factory=stack.analytic, predictor_factory=stack.predictor)
    with TestClient(app, **client_options) as client:
        yield client, stack


HELPERS = (
    "WIDTH", "HEIGHT", "INTRINSICS", "ANALYTIC_ID", "LEARNED_ID", "API_KEY", "OTHER_KEY",
    "depth_mm", "png_bytes", "tiff_bytes", "npy_bytes", "b64", "json_request",
    "assert_error", "ProbeStack", "ProbePredictor", "probe_model_loader", "probe_client",
    "TestClient", "Settings",
)


@pytest.fixture
def h() -> SimpleNamespace:
    """The helpers above (test modules cannot import conftest under importlib mode)."""
    return SimpleNamespace(**{name: globals()[name] for name in HELPERS})


@pytest.fixture
def client() -> Iterator[TestClient]:
    """A client of the default app (analytic default policy) with the probe predictor."""
    with probe_client() as (test_client, _):
        yield test_client
