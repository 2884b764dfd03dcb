"""Fault handling: failing inference, unexpected errors, missing or corrupted models."""

from __future__ import annotations

import logging

import pytest

from service.api.registry import load_learned_model
from service.settings import Settings


def test_failing_inference_is_500_model_error_and_the_next_request_succeeds(h, caplog) -> None:
    with h.probe_client() as (client, stack):
        stack.each(fail=lambda: RuntimeError("onnxruntime exploded"))
        with caplog.at_level(logging.ERROR, logger="service.api.routes.predict"):
            response = client.post("/v1/predict", json=h.json_request(),
                                   headers={"X-Request-ID": "boom-1"})
        error = h.assert_error(response, 500, "model_error", "policy 'analytic' failed")
        assert "onnxruntime exploded" not in error["message"]  # details stay in the log
        assert "boom-1" in error["message"]
        assert any(r.exc_info and "boom-1" in r.getMessage() for r in caplog.records)
        stack.each(fail=None)
        assert client.post("/v1/predict", json=h.json_request()).status_code == 200


def test_unexpected_exception_is_500_internal_error_and_the_server_goes_on(h, caplog) -> None:
    with h.probe_client() as (client, _):
        registry = client.app.state.registry

        def broken_cards() -> list:
            raise ZeroDivisionError("bug")

        registry.cards = broken_cards
        with caplog.at_level(logging.ERROR, logger="service.api.context"):
            response = client.get("/v1/models")
        h.assert_error(response, 500, "internal_error", "request id")
        assert any(r.exc_info and r.exc_info[0] is ZeroDivisionError for r in caplog.records)
        assert client.get("/healthz").status_code == 200
        assert client.post("/v1/predict", json=h.json_request()).status_code == 200


def test_missing_model_dir_refuses_readiness_saying_why(h, tmp_path) -> None:
    settings = Settings(model_dir=tmp_path / "absent")
    with h.probe_client(settings) as (client, _):
        response = client.get("/readyz")
        error = h.assert_error(response, 503, "not_ready", "does not exist")
        assert "learned" in error["message"]
        assert response.headers["Retry-After"] == "1"
        assert client.get("/healthz").status_code == 200
        assert "suction_grasp_ready 0.0" in client.get("/metrics").text


def test_analytic_still_answers_while_the_model_is_missing(h, tmp_path) -> None:
    with h.probe_client(Settings(model_dir=tmp_path / "absent")) as (client, _):
        response = client.post("/v1/predict", json=h.json_request(policy="analytic"))
        assert response.status_code == 200, response.text
        assert response.json()["policy"] == "analytic"


def test_default_policy_without_model_is_503_model_unavailable(h, tmp_path) -> None:
    with h.probe_client(Settings(model_dir=tmp_path / "absent")) as (client, _):
        response = client.post("/v1/predict", json=h.json_request())
        error = h.assert_error(response, 503, "model_unavailable", "'policy': 'analytic'")
        assert "does not exist" in error["message"]
        assert "Retry-After" in response.headers


def test_corrupted_manifest_refuses_readiness_with_the_loader_reason(h, tmp_path) -> None:
    model = tmp_path / "models" / "net-a"
    model.mkdir(parents=True)
    (model / "manifest.json").write_text("{ this is not json")
    (model / "model.onnx").write_bytes(b"\x00garbage")
    settings = Settings(model_dir=tmp_path / "models")
    with h.probe_client(settings, model_loader=load_learned_model) as (client, _):
        error = h.assert_error(client.get("/readyz"), 503, "not_ready")
        assert "net-a" in error["message"] and "manifest" in error["message"]
        assert client.post("/v1/predict", json=h.json_request(policy="analytic")).status_code \
            == 200


def test_model_dir_without_models_refuses_readiness(h, tmp_path) -> None:
    with h.probe_client(Settings(model_dir=tmp_path)) as (client, _):
        h.assert_error(client.get("/readyz"), 503, "not_ready", "no model")


def test_named_model_that_is_absent_is_reported(h, tmp_path) -> None:
    (tmp_path / "net-a").mkdir()
    (tmp_path / "net-a" / "manifest.json").write_text("{}")
    with h.probe_client(Settings(model_dir=tmp_path, models=["net-b"])) as (client, _):
        h.assert_error(client.get("/readyz"), 503, "not_ready", "'net-b' not found")


def test_broken_analytic_policy_refuses_readiness_but_not_liveness(h) -> None:
    def broken() -> object:
        raise ImportError("scipy missing")

    from service.api import create_app

    app = create_app(Settings(), analytic_factory=broken)
    with h.TestClient(app) as client:
        h.assert_error(client.get("/readyz"), 503, "not_ready", "scipy missing")
        assert client.get("/healthz").status_code == 200
        h.assert_error(client.post("/v1/predict", json=h.json_request()), 503,
                       "model_unavailable")


@pytest.fixture
def learned_client(h, tmp_path):
    (tmp_path / "probe-net").mkdir()
    (tmp_path / "probe-net" / "manifest.json").write_text("{}")
    with h.probe_client(Settings(model_dir=tmp_path)) as (client, stack):
        yield client, stack


def test_loaded_model_makes_learned_the_ready_default(learned_client, h) -> None:
    client, _ = learned_client
    ready = client.get("/readyz")
    assert ready.status_code == 200
    assert "probe-net" in ready.json()["detail"]
    body = client.post("/v1/predict", json=h.json_request()).json()
    assert body["policy"] == "learned"
    assert body["model"]["name"] == "probe-net"
    assert body["model"]["version"] == "1.2.3"


def test_learned_server_still_answers_analytic_on_request(learned_client, h) -> None:
    client, _ = learned_client
    body = client.post("/v1/predict", json=h.json_request(policy="analytic")).json()
    assert body["policy"] == "analytic" and body["model"]["name"] == "analytic"


def test_unknown_model_name_is_422(learned_client, h) -> None:
    client, _ = learned_client
    h.assert_error(client.post("/v1/predict", json=h.json_request(model="other")), 422,
                   "invalid_field", "model: no loaded model is named 'other'")
