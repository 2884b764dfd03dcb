"""One structured access-log line per request; the JSON formatter."""

from __future__ import annotations

import json
import logging
import sys

from service.logging_config import JsonFormatter

ACCESS_LOGGER = "service.api.access"


def _access_records(caplog) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.name == ACCESS_LOGGER]


def test_predict_logs_one_line_with_policy_model_points_and_latency(client, h, caplog) -> None:
    with caplog.at_level(logging.INFO, logger=ACCESS_LOGGER):
        client.post("/v1/predict", json=h.json_request(), headers={"X-Request-ID": "log-1"})
    (record,) = _access_records(caplog)
    fields = record.fields  # type: ignore[attr-defined]
    assert fields["request_id"] == "log-1"
    assert fields["route"] == "/v1/predict" and fields["status"] == 200
    assert fields["policy"] == "analytic" and fields["model_version"] == "test"
    assert fields["num_points"] == 46 and fields["grasps"] == 1
    assert fields["latency_ms"] > 0


def test_refused_requests_are_logged_with_their_status(client, h, caplog) -> None:
    with caplog.at_level(logging.INFO, logger=ACCESS_LOGGER):
        client.post("/v1/predict", json=h.json_request(top_k=0))
    (record,) = _access_records(caplog)
    assert record.fields["status"] == 422  # type: ignore[attr-defined]


def test_probes_log_at_debug_only(client, caplog) -> None:
    with caplog.at_level(logging.INFO, logger=ACCESS_LOGGER):
        client.get("/healthz")
        client.get("/metrics")
    assert _access_records(caplog) == []


def test_json_formatter_writes_fields_and_tracebacks() -> None:
    try:
        raise ValueError("bad")
    except ValueError:
        record = logging.LogRecord("x", logging.ERROR, __file__, 1, "failed %s", ("req",),
                                   exc_info=sys.exc_info())
    record.fields = {"request_id": "r-1", "status": 500}
    entry = json.loads(JsonFormatter().format(record))
    assert entry["message"] == "failed req" and entry["level"] == "ERROR"
    assert entry["request_id"] == "r-1" and entry["status"] == 500
    assert "ValueError: bad" in entry["exc_info"]
    assert entry["ts"].endswith("+00:00")
