"""/healthz, /readyz, /v1/models, /metrics, /docs, /openapi.json (and its golden file)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from prometheus_client.parser import text_string_to_metric_families

from service.api import create_app
from service.settings import Settings

GOLDEN = Path(__file__).parent / "golden" / "openapi.json"
UPDATE_ENV = "UPDATE_GOLDEN"


def test_healthz_is_ok(client) -> None:
    response = client.get("/healthz")
    assert response.status_code == 200
    assert response.json()["status"] == "ok"


def test_readyz_is_ready_with_the_analytic_default(client) -> None:
    response = client.get("/readyz")
    assert response.status_code == 200
    assert response.json() == {"status": "ready", "detail": "analytic policy ready"}


def test_readyz_is_503_before_the_lifespan_ran(h) -> None:
    app = create_app(Settings())
    client = h.TestClient(app)  # not entered: no lifespan, nothing loaded
    h.assert_error(client.get("/readyz"), 503, "not_ready", "starting")
    h.assert_error(client.post("/v1/predict", json=h.json_request()), 503, "not_ready")
    assert client.get("/healthz").status_code == 200


def test_models_lists_the_analytic_policy_as_default(client) -> None:
    body = client.get("/v1/models").json()
    assert body["default_policy"] == "analytic"
    assert body["models"] == [{
        "name": "analytic", "version": "test", "sha256": "a" * 64, "policy": "analytic",
        "num_points": None, "default": True, "metrics": {}, "inputs": [], "outputs": [],
    }]


def test_models_lists_a_loaded_model_with_its_card(h, tmp_path) -> None:
    (tmp_path / "manifest.json").write_text("{}")
    with h.probe_client(Settings(model_dir=tmp_path)) as (client, _):
        body = client.get("/v1/models").json()
    assert body["default_policy"] == "learned"
    learned = [m for m in body["models"] if m["policy"] == "learned"]
    assert learned == [{
        "name": "probe-net", "version": "1.2.3", "sha256": "b" * 64, "policy": "learned",
        "num_points": 1024, "default": True, "metrics": {"top1_success": 0.9},
        "inputs": [], "outputs": [],
    }]
    assert [m["default"] for m in body["models"] if m["policy"] == "analytic"] == [False]


def _families(text: str) -> dict:
    return {family.name: family for family in text_string_to_metric_families(text)}


def test_metrics_count_requests_by_route_and_status(client, h) -> None:
    client.post("/v1/predict", json=h.json_request())
    client.post("/v1/predict", json=h.json_request(top_k=0))
    client.get("/no/such/path")
    families = _families(client.get("/metrics").text)
    samples = {(s.labels["route"], s.labels["status"]): s.value
               for s in families["suction_grasp_http_requests"].samples
               if s.name.endswith("_total")}
    assert samples[("/v1/predict", "200")] == 1
    assert samples[("/v1/predict", "422")] == 1
    assert samples[("unmatched", "404")] == 1


def test_metrics_have_stage_histograms_and_model_info(client, h) -> None:
    client.post("/v1/predict", json=h.json_request())
    response = client.get("/metrics")
    assert response.headers["content-type"].startswith("text/plain")
    families = _families(response.text)
    stages = {s.labels["stage"] for s in families["suction_grasp_stage_duration_seconds"].samples
              if s.name.endswith("_count")}
    assert {"decode", "inference", "total", "queue"} <= stages
    info = families["suction_grasp_model_info"].samples[0]
    assert info.labels == {"policy": "analytic", "name": "analytic", "version": "test",
                           "sha256": "a" * 64}
    assert families["suction_grasp_ready"].samples[0].value == 1
    assert "suction_grasp_inferences_in_flight" in families
    assert "suction_grasp_inferences_queued" in families


def test_each_app_has_its_own_metrics(h) -> None:
    with h.probe_client() as (first, _), h.probe_client() as (second, _):
        first.get("/healthz")
        first.get("/healthz")
        second.get("/healthz")
        count = 'suction_grasp_http_requests_total{method="GET",route="/healthz",status="200"}'
        assert f"{count} 2.0" in first.get("/metrics").text
        assert f"{count} 1.0" in second.get("/metrics").text


def test_docs_page_is_served(client) -> None:
    response = client.get("/docs")
    assert response.status_code == 200
    assert "swagger" in response.text.lower()


def test_openapi_documents_both_predict_content_types(client) -> None:
    document = client.get("/openapi.json").json()
    for path in ("/v1/predict", "/predict"):
        content = document["paths"][path]["post"]["requestBody"]["content"]
        assert content["application/json"]["schema"]["$ref"].endswith("/PredictRequest")
        multipart = content["multipart/form-data"]["schema"]
        assert multipart["required"] == ["depth", "request"]
    schemas = document["components"]["schemas"]
    assert {"PredictRequest", "PredictOptions", "DepthImage", "Intrinsics",
            "PredictResponse", "ErrorResponse"} <= set(schemas)
    assert set(document["components"]["securitySchemes"]) == {"bearerAuth", "apiKeyHeader"}


def test_openapi_matches_the_golden_file(client) -> None:
    document = client.get("/openapi.json").json()
    document["info"]["version"] = "<version>"  # the package version is not the contract
    text = json.dumps(document, indent=2, sort_keys=True) + "\n"
    if os.environ.get(UPDATE_ENV) == "1":
        GOLDEN.parent.mkdir(parents=True, exist_ok=True)
        GOLDEN.write_text(text)
    assert GOLDEN.is_file(), f"no golden file; run with {UPDATE_ENV}=1 to write it"
    assert text == GOLDEN.read_text(), (
        f"the OpenAPI schema changed; if deliberate, regenerate with {UPDATE_ENV}=1"
    )


def test_openapi_is_the_same_with_auth_on(h) -> None:
    settings = Settings(auth_enabled=True, api_keys=[h.API_KEY])
    with h.probe_client() as (plain, _), h.probe_client(settings) as (secured, _):
        assert plain.get("/openapi.json").json() == secured.get("/openapi.json").json()
