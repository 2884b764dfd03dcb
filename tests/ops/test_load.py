"""Bounded load test of a real uvicorn server on loopback.

Eight closed-loop clients for a bounded time, then a burst of four times as many
requests at once, against a server whose capacity (``max_inflight`` + ``max_queue``)
is below both. The server must shed the excess with clean 503s (``Retry-After``, the
error body), never answer another 5xx or drop a connection, keep /healthz fast while
saturated, and still answer normally afterwards. The load generator is the one of
``benchmarks/load.py``; traffic goes to 127.0.0.1 only.
"""

from __future__ import annotations

import concurrent.futures
import time

import httpx
import pytest

pytestmark = pytest.mark.slow

CLIENTS = 8
SUSTAINED_S = 20.0
#: Hard cap on requests of the sustained phase, whatever the server's speed.
SUSTAINED_MAX_REQUESTS = 4000
BURST = 4 * CLIENTS
MAX_INFLIGHT = 2
MAX_QUEUE = 4
RETRY_AFTER_S = 1
#: Generous deadline: this test is about shedding load, not about the deadline, and
#: the CI machine's two cores are shared by the clients and the server.
REQUEST_TIMEOUT_S = 30
#: A smaller image than the benchmark's, so 20 s gives enough samples on 2 cores.
WIDTH, HEIGHT = 320, 240
#: Liveness must not queue behind inferences: the kubelet's probe timeout is 5 s.
HEALTHZ_BUDGET_S = 2.0
SERVER_SETTINGS = {
    "HOST": "127.0.0.1",
    "MAX_INFLIGHT": str(MAX_INFLIGHT),
    "MAX_QUEUE": str(MAX_QUEUE),
    "RETRY_AFTER_S": str(RETRY_AFTER_S),
    "REQUEST_TIMEOUT_S": str(REQUEST_TIMEOUT_S),
    "AUTH_ENABLED": "false",
    "LOG_LEVEL": "WARNING",
    "LOG_FORMAT": "json",
}


@pytest.fixture(scope="module")
def server(load_benchmark):
    pytest.importorskip("service.api.app", reason="service.api.app not written yet")
    with load_benchmark.local_server(SERVER_SETTINGS) as running:
        yield running


@pytest.fixture(scope="module")
def body(load_benchmark) -> bytes:
    return load_benchmark.make_payload(WIDTH, HEIGHT)


@pytest.fixture(scope="module")
def sustained(load_benchmark, server, body):
    result = load_benchmark.run_level(
        server.url, body, CLIENTS, SUSTAINED_S, max_requests=SUSTAINED_MAX_REQUESTS,
    )
    result.server_rss_mib, result.server_peak_rss_mib = load_benchmark.rss_mib(server.pid)
    print(f"\nsustained {CLIENTS} clients: {result.summary()}")
    return result


@pytest.fixture(scope="module")
def burst(load_benchmark, server, body, sustained):
    # Ordered after the sustained phase so its figures are not disturbed.
    result = load_benchmark.run_burst(server.url, body, BURST)
    print(f"\nburst of {BURST}: {result.summary()}")
    return result


def _assert_clean(result) -> None:
    assert result.server_errors == {}, f"5xx answers: {result.server_errors}"
    assert result.transport_errors == {}, f"dropped connections: {result.transport_errors}"
    assert result.client_errors == {}, f"valid requests refused: {result.client_errors}"
    assert result.unavailable_without_retry_after == 0
    assert set(result.unavailable_codes) <= {"overloaded"}, result.unavailable_codes


def test_sustained_load_has_no_server_errors(sustained):
    _assert_clean(sustained)
    assert sustained.ok >= CLIENTS, "the server answered almost nothing in 20 s"
    assert sustained.throughput_rps > 0


def test_sustained_load_is_bounded_in_time(sustained):
    # Requests in flight at the deadline finish within one request timeout.
    assert sustained.duration_s < SUSTAINED_S + REQUEST_TIMEOUT_S


def test_burst_beyond_capacity_is_shed_with_clean_503s(burst):
    _assert_clean(burst)
    assert burst.requests == BURST
    assert burst.ok >= MAX_INFLIGHT, "admitted requests must still be answered"
    # 32 at once against 2 running + 4 queued: most must be refused, immediately (a
    # fast machine may finish a few inferences while the burst is still arriving).
    assert burst.unavailable >= BURST // 2


def _metric(text: str, name: str, labels: str = "") -> float:
    """Value of one sample of the Prometheus text ``text`` (0 when absent)."""
    prefix = f"{name}{{{labels}}} " if labels else f"{name} "
    for line in text.splitlines():
        if line.startswith(prefix):
            return float(line.split()[-1])
    return 0.0


def test_saturation_is_bounded_and_healthz_stays_fast(load_benchmark, server, body, burst):
    overloaded = ("suction_grasp_rejected_requests_total", 'reason="overloaded"')
    with httpx.Client(base_url=server.url, timeout=10.0, trust_env=False) as client:
        before = _metric(client.get("/metrics").text, *overloaded)
        with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:
            flood = pool.submit(load_benchmark.run_burst, server.url, body, BURST)
            time.sleep(0.2)  # let the burst fill every slot and the queue
            start = time.perf_counter()
            health = client.get("/healthz")
            health_s = time.perf_counter() - start
            during = client.get("/metrics").text
            flooded = flood.result()
        after = _metric(client.get("/metrics").text, *overloaded)
    assert health.status_code == 200
    assert health_s < HEALTHZ_BUDGET_S
    _assert_clean(flooded)
    # The server's own accounting: never more running or waiting than configured, and
    # every 503 the clients saw counted as load shed.
    assert _metric(during, "suction_grasp_inferences_in_flight") <= MAX_INFLIGHT
    assert _metric(during, "suction_grasp_inferences_queued") <= MAX_QUEUE
    assert after - before == flooded.unavailable > 0


def test_server_still_answers_after_the_load(load_benchmark, server, body, burst):
    assert server.process.poll() is None, "the server process died"
    with httpx.Client(base_url=server.url, timeout=REQUEST_TIMEOUT_S, trust_env=False) as client:
        assert client.get("/healthz").status_code == 200
        assert client.get("/readyz").status_code == 200
        response = client.post("/v1/predict", content=body,
                               headers={"Content-Type": "application/json"})
        assert response.status_code == 200, response.text[:500]
        assert response.json()["grasps"], "the rendered scene has graspable surfaces"
        assert client.get("/metrics").status_code == 200


def test_503_answers_carry_the_error_body(server, body):
    # Saturate with raw requests and read one 503 in full.
    with httpx.Client(base_url=server.url, timeout=REQUEST_TIMEOUT_S, trust_env=False,
                      limits=httpx.Limits(max_connections=BURST)) as client:
        def post() -> httpx.Response:
            return client.post("/v1/predict", content=body,
                               headers={"Content-Type": "application/json"})

        with concurrent.futures.ThreadPoolExecutor(max_workers=BURST) as pool:
            responses = list(pool.map(lambda _: post(), range(BURST)))
    refused = [r for r in responses if r.status_code == 503]
    assert refused, [r.status_code for r in responses]
    for response in refused:
        assert int(response.headers["Retry-After"]) == RETRY_AFTER_S
        error = response.json()["error"]
        assert error["code"] == "overloaded"
        assert error["request_id"] == response.headers["X-Request-ID"]
        assert error["message"]
    assert all(r.status_code in (200, 503) for r in responses)
