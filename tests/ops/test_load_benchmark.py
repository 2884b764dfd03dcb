"""The bookkeeping of benchmarks/load.py: percentiles and how answers are classified."""

from __future__ import annotations

import json

import httpx
import pytest


@pytest.fixture(scope="module")
def bench(load_benchmark):
    return load_benchmark


def _response(status: int, headers: dict[str, str] | None = None, body: object = None):
    content = json.dumps(body).encode() if body is not None else b""
    return httpx.Response(status, headers=headers or {}, content=content)


def test_percentile_is_nearest_rank(bench):
    values = [float(v) for v in range(1, 101)]
    assert bench.percentile(values, 50) == 50.0
    assert bench.percentile(values, 99) == 99.0
    assert bench.percentile(values, 100) == 100.0
    assert bench.percentile([7.0], 99) == 7.0


def test_percentile_of_nothing_is_nan(bench):
    assert bench.percentile([], 50) != bench.percentile([], 50)  # NaN


def test_answers_are_classified(bench):
    result = bench.LevelResult(concurrency=1, duration_s=2.0)
    overloaded = {"error": {"code": "overloaded", "message": "m", "request_id": "r"}}
    bench._record(result, _response(200), 0.25)
    bench._record(result, _response(503, {"Retry-After": "1"}, overloaded), 0.01)
    bench._record(result, _response(503, {}, overloaded), 0.01)
    bench._record(result, _response(504), 10.0)
    bench._record(result, _response(422), 0.01)
    assert result.ok == 1 and result.latencies_ok_ms == [250.0]
    assert result.unavailable == 2 and result.unavailable_without_retry_after == 1
    assert result.unavailable_codes == {"overloaded": 2}
    assert result.server_errors == {504: 1} and result.client_errors == {422: 1}
    assert result.requests == 5
    assert result.failures == 1, "a 504 is a failure, a 503 is not"
    assert result.throughput_rps == 0.5
    assert result.unavailable_share == 0.4


def test_summary_is_json_serialisable(bench):
    result = bench.LevelResult(concurrency=4, duration_s=1.0, latencies_ok_ms=[10.0, 30.0])
    record = json.loads(json.dumps(result.summary()))
    assert record["p50_ms"] == 10.0 and record["p99_ms"] == 30.0 and record["ok"] == 2


def test_payload_matches_its_intrinsics(bench):
    from service.schemas import PredictRequest

    request = PredictRequest.model_validate_json(bench.make_payload(64, 48))
    assert (request.intrinsics.width, request.intrinsics.height) == (64, 48)
    assert request.depth.encoding == "png"
