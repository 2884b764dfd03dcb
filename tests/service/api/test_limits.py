"""Body limit while reading, bounded in-flight inferences and queue, per-request deadline."""

from __future__ import annotations

import threading
import time

import anyio
import pytest

from service.api import create_app
from service.api.limiter import DeadlineExceededError, InferenceLimiter
from service.errors import ServiceUnavailableError
from service.settings import Settings

WAIT_S = 5.0


def _wait_until(predicate, timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        time.sleep(0.005)


# --------------------------------------------------------------------------- body limit


def _asgi_post(app, headers: list[tuple[bytes, bytes]], receive) -> tuple[int, dict, bytes]:
    """Call the ASGI app directly; returns (status, headers, body)."""
    scope = {
        "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
        "scheme": "http", "path": "/v1/predict", "raw_path": b"/v1/predict",
        "query_string": b"", "root_path": "", "headers": headers,
        "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80),
    }
    sent: list[dict] = []

    async def send(message: dict) -> None:
        sent.append(message)

    anyio.run(app, scope, receive, send)
    start = next(m for m in sent if m["type"] == "http.response.start")
    body = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    return start["status"], {k.decode(): v.decode() for k, v in start["headers"]}, body


def test_declared_content_length_over_limit_is_413_without_reading_the_body() -> None:
    app = create_app(Settings(max_body_bytes=1024))

    async def receive_must_not_be_called() -> dict:
        raise AssertionError("the body was read")

    status, headers, body = _asgi_post(
        app, [(b"content-type", b"application/json"), (b"content-length", b"1073741824"),
              (b"x-request-id", b"big-1")],
        receive_must_not_be_called,
    )
    assert status == 413
    assert headers["x-request-id"] == "big-1"
    assert b'"payload_too_large"' in body and b"1073741824 bytes" in body


def test_streamed_body_over_limit_is_413_after_reading_at_most_the_limit() -> None:
    limit = 64 * 1024
    chunk = b"x" * 4096
    offered = 1000  # 4 MB, sent chunked (no Content-Length)
    consumed = 0

    async def receive() -> dict:
        nonlocal consumed
        consumed += 1
        return {"type": "http.request", "body": chunk, "more_body": consumed < offered}

    app = create_app(Settings(max_body_bytes=limit))
    status, _, body = _asgi_post(app, [(b"content-type", b"application/json")], receive)
    assert status == 413
    assert b"limit of 65536 bytes" in body
    assert consumed * len(chunk) <= limit + len(chunk)


def test_body_slower_than_the_deadline_is_408() -> None:
    chunks = 0

    async def slow_receive() -> dict:
        nonlocal chunks
        chunks += 1
        await anyio.sleep(0.05)
        return {"type": "http.request", "body": b" ", "more_body": True}

    app = create_app(Settings(request_timeout_s=0.2))
    started = time.monotonic()
    status, headers, body = _asgi_post(app, [(b"content-type", b"application/json")],
                                       slow_receive)
    assert status == 408
    assert b'"request_timeout"' in body and b"within 0.2 s" in body
    assert headers["connection"] == "close"
    assert time.monotonic() - started < 2.0
    assert chunks < 10


def test_malformed_content_length_is_400() -> None:
    app = create_app(Settings())

    async def receive() -> dict:
        return {"type": "http.request", "body": b"", "more_body": False}

    status, _, body = _asgi_post(app, [(b"content-length", b"lots")], receive)
    assert status == 400
    assert b"Content-Length" in body


def test_body_within_limit_is_accepted(h) -> None:
    body = h.json_request()
    with h.probe_client(Settings(max_body_bytes=4096)) as (client, _):
        assert client.post("/v1/predict", json=body).status_code == 200


# --------------------------------------------------------------------------- backpressure


def test_full_limiter_answers_503_overloaded_with_retry_after(h) -> None:
    settings = Settings(max_inflight=1, max_queue=1, retry_after_s=3)
    gate = threading.Event()
    with h.probe_client(settings) as (client, stack):
        stack.each(gate=gate)
        limiter = client.app.state.limiter
        results: list[int] = []

        def call() -> None:
            results.append(client.post("/v1/predict", json=h.json_request()).status_code)

        threads = [threading.Thread(target=call) for _ in range(2)]
        try:
            threads[0].start()
            _wait_until(lambda: limiter.running == 1)
            threads[1].start()
            _wait_until(lambda: limiter.waiting == 1)
            started = time.monotonic()
            refused = client.post("/v1/predict", json=h.json_request())
            assert time.monotonic() - started < 1.0  # immediate, not queued
            error = h.assert_error(refused, 503, "overloaded")
            assert refused.headers["Retry-After"] == "3"
            assert "1 inferences running, 1 queued" in error["message"]
            # Refused before the body is read: an unparsable body gets 503, not 422.
            h.assert_error(client.post("/v1/predict", content=b"{",
                                       headers={"Content-Type": "application/json"}),
                           503, "overloaded")
            metrics = client.get("/metrics").text
            assert 'suction_grasp_rejected_requests_total{reason="overloaded"} 2.0' in metrics
            assert "suction_grasp_inferences_queued 1.0" in metrics
            assert "suction_grasp_inferences_in_flight 1.0" in metrics
        finally:
            gate.set()
            for thread in threads:
                thread.join(WAIT_S)
        assert results == [200, 200]
        assert client.post("/v1/predict", json=h.json_request()).status_code == 200


# --------------------------------------------------------------------------- deadline


def test_inference_past_the_deadline_is_504_and_keeps_its_slot(h) -> None:
    # Long enough for the request to reach its slot on a busy machine before it passes.
    settings = Settings(max_inflight=1, max_queue=0, request_timeout_s=1.0)
    gate = threading.Event()
    with h.probe_client(settings) as (client, stack):
        stack.each(gate=gate)
        try:
            h.assert_error(client.post("/v1/predict", json=h.json_request()), 504,
                           "deadline_exceeded", "deadline")
            # The overrun inference still runs and still holds the only slot.
            assert client.app.state.limiter.running == 1
            h.assert_error(client.post("/v1/predict", json=h.json_request()), 503, "overloaded")
        finally:
            gate.set()
        _wait_until(lambda: client.app.state.limiter.running == 0)
        stack.each(gate=None)
        assert client.post("/v1/predict", json=h.json_request()).status_code == 200
        assert 'reason="deadline"' in client.get("/metrics").text


def test_deadline_passing_in_the_queue_is_504(h) -> None:
    # The deadline must leave the first request time to reach its slot on a busy machine
    # (decoding the request comes first); the second then waits it out in the queue.
    settings = Settings(max_inflight=1, max_queue=2, request_timeout_s=1.5)
    gate = threading.Event()
    with h.probe_client(settings) as (client, stack):
        stack.each(gate=gate)
        first: list[int] = []
        thread = threading.Thread(target=lambda: first.append(
            client.post("/v1/predict", json=h.json_request()).status_code))
        try:
            thread.start()
            _wait_until(lambda: client.app.state.limiter.running == 1)
            error = h.assert_error(client.post("/v1/predict", json=h.json_request()), 504,
                                   "deadline_exceeded")
            assert "waiting for an inference slot" in error["message"]
        finally:
            gate.set()
            thread.join(WAIT_S)
        assert first == [504]


# --------------------------------------------------------------------------- limiter unit


def test_limiter_refuses_at_once_when_queue_is_full() -> None:
    limiter = InferenceLimiter(1, 0, retry_after_s=2)
    gate = threading.Event()
    runner = threading.Thread(target=lambda: limiter.run(gate.wait, time.monotonic() + WAIT_S))
    runner.start()
    try:
        _wait_until(lambda: limiter.running == 1)
        with pytest.raises(ServiceUnavailableError) as info:
            limiter.run(lambda: None, time.monotonic() + WAIT_S)
        assert info.value.code == "overloaded" and info.value.retry_after_s == 2
    finally:
        gate.set()
        runner.join(WAIT_S)
        limiter.shutdown()


def test_limiter_runs_queued_jobs_in_turn_and_publishes_counts() -> None:
    seen: list[tuple[int, int]] = []
    limiter = InferenceLimiter(2, 4, retry_after_s=1,
                               on_change=lambda r, w: seen.append((r, w)))
    results = []
    threads = [threading.Thread(target=lambda i=i: results.append(
        limiter.run(lambda: (time.sleep(0.02), i)[1], time.monotonic() + WAIT_S)))
        for i in range(6)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(WAIT_S)
    limiter.shutdown()
    assert sorted(results) == list(range(6))
    assert max(r for r, _ in seen) == 2
    assert seen[-1] == (0, 0)


def test_limiter_propagates_job_errors_and_frees_the_slot() -> None:
    limiter = InferenceLimiter(1, 0, retry_after_s=1)

    def boom() -> None:
        raise RuntimeError("kaputt")

    with pytest.raises(RuntimeError, match="kaputt"):
        limiter.run(boom, time.monotonic() + WAIT_S)
    _wait_until(lambda: limiter.running == 0)
    assert limiter.run(lambda: 7, time.monotonic() + WAIT_S) == 7
    limiter.shutdown()


def test_limiter_deadline_in_the_past_is_504_for_a_waiter() -> None:
    limiter = InferenceLimiter(1, 1, retry_after_s=1)
    gate = threading.Event()
    runner = threading.Thread(target=lambda: limiter.run(gate.wait, time.monotonic() + WAIT_S))
    runner.start()
    try:
        _wait_until(lambda: limiter.running == 1)
        with pytest.raises(DeadlineExceededError):
            limiter.run(lambda: None, time.monotonic() + 0.05)
        assert limiter.waiting == 0
    finally:
        gate.set()
        runner.join(WAIT_S)
        limiter.shutdown()
