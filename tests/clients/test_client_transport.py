"""The sync and async shells over ``httpx.MockTransport``: retries, errors, headers."""

from __future__ import annotations

import asyncio

import httpx
import numpy as np
import pytest
from _client_fakes import FakeGraspServer, error_json, intrinsics_for, predict_json

from clients import (
    APIConnectionError,
    APITimeoutError,
    AsyncGraspClient,
    AuthenticationError,
    GraspClient,
    RetryPolicy,
    ServerError,
    ServiceUnavailableError,
    ValidationError,
)

DEPTH = np.full((12, 16), 800, dtype=np.uint16)
INTRINSICS = intrinsics_for(16, 12)
FAST_RETRIES = RetryPolicy(max_attempts=4, initial_backoff_s=0.01, max_backoff_s=0.02)


class Scripted:
    """Answers from a script: each item is a response factory or an exception to raise."""

    def __init__(self, *script) -> None:
        self.script = list(script)
        self.requests: list[httpx.Request] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        item = self.script.pop(0) if len(self.script) > 1 else self.script[0]
        if isinstance(item, Exception):
            raise item
        return item()


def ok() -> httpx.Response:
    return httpx.Response(200, json=predict_json([]))


def unavailable(retry_after: str | None = None) -> httpx.Response:
    headers = {"Retry-After": retry_after} if retry_after else {}
    return httpx.Response(503, json=error_json("unavailable", "model loading"), headers=headers)


def _sync(handler, sleeps: list[float], **kwargs) -> GraspClient:
    kwargs.setdefault("retry", FAST_RETRIES)
    return GraspClient("http://svc", transport=httpx.MockTransport(handler), sleep=sleeps.append,
                       rng=np.random.default_rng(0), **kwargs)


def _async(handler, sleeps: list[float], **kwargs) -> AsyncGraspClient:
    async def record(seconds: float) -> None:
        sleeps.append(seconds)

    kwargs.setdefault("retry", FAST_RETRIES)
    return AsyncGraspClient("http://svc", transport=httpx.MockTransport(handler), sleep=record,
                            rng=np.random.default_rng(0), **kwargs)


# --------------------------------------------------------------------------- sync


def test_503_then_success_is_retried_honouring_retry_after():
    handler, sleeps = Scripted(lambda: unavailable("0.25"), ok), []
    with _sync(handler, sleeps) as client:
        result = client.predict(DEPTH, INTRINSICS)
    assert len(handler.requests) == 2 and sleeps == [0.25]
    assert len(result) == 0
    # The same body is sent again.
    assert handler.requests[0].content == handler.requests[1].content


def test_503_until_attempts_run_out_raises_service_unavailable():
    handler, sleeps = Scripted(unavailable), []
    with _sync(handler, sleeps) as client, pytest.raises(ServiceUnavailableError) as info:
        client.predict(DEPTH, INTRINSICS)
    assert len(handler.requests) == FAST_RETRIES.max_attempts
    assert len(sleeps) == FAST_RETRIES.max_attempts - 1
    assert info.value.code == "unavailable"


def test_500_is_not_retried():
    handler = Scripted(lambda: httpx.Response(500, json=error_json("internal_error", "boom")))
    with _sync(handler, []) as client, pytest.raises(ServerError):
        client.predict(DEPTH, INTRINSICS)
    assert len(handler.requests) == 1


def test_422_is_not_retried_and_names_the_field():
    handler = Scripted(lambda: httpx.Response(
        422, json=error_json("invalid_field", "camera_to_base: not a rigid transform", "rq")))
    with _sync(handler, []) as client, pytest.raises(ValidationError) as info:
        client.predict(DEPTH, INTRINSICS)
    assert len(handler.requests) == 1
    assert "camera_to_base" in info.value.message and info.value.request_id == "rq"


def test_connection_error_is_retried_then_succeeds():
    handler, sleeps = Scripted(httpx.ConnectError("refused"), httpx.ReadError("reset"), ok), []
    with _sync(handler, sleeps) as client:
        client.predict(DEPTH, INTRINSICS)
    assert len(handler.requests) == 3 and len(sleeps) == 2
    assert all(0 < s <= FAST_RETRIES.max_backoff_s for s in sleeps)


def test_persistent_connection_error_raises_api_connection_error():
    handler = Scripted(httpx.ConnectError("refused"))
    with _sync(handler, []) as client, pytest.raises(APIConnectionError, match="http://svc"):
        client.predict(DEPTH, INTRINSICS)
    assert len(handler.requests) == FAST_RETRIES.max_attempts


def test_timeout_raises_api_timeout_error():
    handler = Scripted(httpx.ReadTimeout("slow"))
    client = _sync(handler, [], retry=RetryPolicy(max_attempts=1))
    with client, pytest.raises(APITimeoutError):
        client.predict(DEPTH, INTRINSICS)


def test_api_key_and_request_id_are_sent_and_echoed():
    server = FakeGraspServer()
    with _sync(server, [], api_key="top-secret") as client:
        result = client.predict(DEPTH, INTRINSICS, request_id="robot-42")
    sent = server.requests[0]
    assert sent.headers["Authorization"] == "Bearer top-secret"
    assert sent.headers["X-Request-ID"] == "robot-42"
    assert sent.headers["Content-Type"] == "application/json"
    assert result.request_id == "robot-42"


def test_predict_sends_top_k_and_returns_ranked_typed_grasps():
    server = FakeGraspServer()
    with _sync(server, []) as client:
        result = client.predict(DEPTH, INTRINSICS, top_k=5, policy="analytic")
    assert server.bodies[0].top_k == 5 and server.bodies[0].policy == "analytic"
    assert [g.rank for g in result] == list(range(5))
    assert np.all(np.diff(result.scores) < 0)
    np.testing.assert_allclose(result.positions[:, 2], 0.8)


def test_health_ready_and_models():
    models = {"models": [{"name": "analytic", "version": "1", "sha256": "ab",
                          "policy": "analytic", "default": True, "extra": 3}],
              "default_policy": "analytic"}

    def handler(request: httpx.Request) -> httpx.Response:
        if request.url.path == "/healthz":
            return httpx.Response(200, json={"status": "ok"})
        if request.url.path == "/readyz":
            return httpx.Response(503, json=error_json("not_ready", "loading"))
        return httpx.Response(200, json=models)

    with _sync(handler, []) as client:
        assert client.health().status == "ok"
        assert client.ready() is False
        assert client.models().models[0].name == "analytic"


def test_ready_raises_for_errors_other_than_503():
    handler = Scripted(lambda: httpx.Response(401, json=error_json("unauthorized", "key")))
    with _sync(handler, []) as client, pytest.raises(AuthenticationError) as info:
        client.ready()
    assert info.value.status_code == 401 and len(handler.requests) == 1


def test_wait_until_ready_polls_through_unreachable_and_not_ready():
    handler = Scripted(httpx.ConnectError("down"), unavailable,
                       lambda: httpx.Response(200, json={"status": "ready"}))
    sleeps: list[float] = []
    with _sync(handler, sleeps) as client:
        assert client.wait_until_ready(10.0, poll_interval_s=0.1) is True
    assert sleeps == [0.1, 0.1]


def test_wait_until_ready_gives_up_at_the_deadline():
    now = [0.0]

    def sleep(seconds: float) -> None:
        now[0] += seconds

    client = GraspClient("http://svc", transport=httpx.MockTransport(Scripted(unavailable)),
                         sleep=sleep, clock=lambda: now[0])
    with client:
        assert client.wait_until_ready(1.0, poll_interval_s=0.3) is False
    assert now[0] == pytest.approx(0.9)


def test_base_url_path_prefix_is_kept():
    seen: list[str] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request.url.path)
        return httpx.Response(200, json={"status": "ok"})

    with GraspClient("http://gateway/grasp/", transport=httpx.MockTransport(handler)) as client:
        client.health()
    assert seen == ["/grasp/healthz"]


# --------------------------------------------------------------------------- async


def test_async_503_then_success_is_retried():
    async def run():
        handler, sleeps = Scripted(lambda: unavailable("0.5"), ok), []
        async with _async(handler, sleeps) as client:
            result = await client.predict(DEPTH, INTRINSICS)
        return handler, sleeps, result

    handler, sleeps, result = asyncio.run(run())
    assert len(handler.requests) == 2 and sleeps == [0.5] and len(result) == 0


def test_async_connection_error_is_retried_and_500_is_not():
    async def run():
        handler = Scripted(httpx.ConnectError("refused"),
                           lambda: httpx.Response(500, json=error_json("internal_error", "x")))
        async with _async(handler, []) as client:
            with pytest.raises(ServerError):
                await client.predict(DEPTH, INTRINSICS)
        return handler

    assert len(asyncio.run(run()).requests) == 2


def test_async_predict_health_and_request_id():
    async def run():
        server = FakeGraspServer()
        async with _async(server, [], api_key="k") as client:
            health = await client.health()
            ready = await client.ready()
            result = await client.predict(DEPTH, INTRINSICS, request_id="a-1", top_k=3)
        return server, health, ready, result

    server, health, ready, result = asyncio.run(run())
    assert health.status == "ok" and ready is True
    assert result.request_id == "a-1" and len(result) == 3
    assert server.requests[-1].headers["Authorization"] == "Bearer k"
