"""``report``, ``feedback_stats``, ``recorded`` and the fallback helper's reports,
through the real app (ASGI, lifespan run) with its own SQLite database."""

from __future__ import annotations

import asyncio
import datetime

import httpx
import pytest
from test_client_app import DEPTH_MM, INTRINSICS, T_BASE_CAM, Borrowed, SyncASGIBridge

from clients import (
    AsyncGraspClient,
    ConflictError,
    GraspClient,
    NotFoundError,
    ValidationError,
    apick_with_fallback,
    pick_with_fallback,
)
from clients._core import build_feedback_request, feedback_stats_path, recorded_answer_path
from service.api.app import create_app
from service.settings import Settings


@pytest.fixture
def app(tmp_path):
    return create_app(Settings(data_dir=tmp_path))


@pytest.fixture
def client(app):
    bridge = SyncASGIBridge(app)
    with GraspClient("http://grasp.test", transport=Borrowed(bridge)) as client:
        yield client
    bridge.close()


def test_report_is_created_then_repeated_then_conflicts(client):
    result = client.predict(DEPTH_MM, INTRINSICS, T_BASE_CAM, top_k=3, policy="analytic")
    first = client.report(result, result.grasps[1], success=False, reason="no_seal",
                          vacuum=-0.2, robot="cell-1")
    assert (first.request_id, first.rank, first.outcome) == (result.request_id, 1, "failure")
    assert client.report(result, 1, success=False) == first
    with pytest.raises(ConflictError) as conflict:
        client.report(result, 1, success=True)
    assert conflict.value.status_code == 409 and conflict.value.code == "conflict"
    with pytest.raises(NotFoundError) as unknown:
        client.report("never-answered", 0, outcome="success")
    assert unknown.value.code == "unknown_request"
    with pytest.raises(ValidationError, match="rank"):
        client.report(result, len(result.grasps), success=True)
    recorded = client.recorded(result.request_id)
    assert recorded.grasps == result.grasps
    assert [(f.rank, f.outcome, f.reason, f.robot) for f in recorded.feedback] == [
        (1, "failure", "no_seal", "cell-1")]
    stats = client.feedback_stats(policy="analytic")
    assert (stats.total, stats.successes, stats.success_rate) == (1, 0, 0.0)


def test_report_needs_exactly_one_of_success_and_outcome():
    with pytest.raises(ValueError, match="exactly one"):
        build_feedback_request("r", 0)
    with pytest.raises(ValueError, match="exactly one"):
        build_feedback_request("r", 0, success=True, outcome="success")
    assert build_feedback_request("r", 2, success=False).outcome == "failure"


def test_query_and_path_are_escaped():
    when = datetime.datetime(2026, 3, 1, 12, tzinfo=datetime.UTC)
    assert feedback_stats_path(since=when, policy="learned") == (
        "/v1/feedback/stats?since=2026-03-01T12%3A00%3A00%2B00%3A00&policy=learned")
    assert feedback_stats_path() == "/v1/feedback/stats"
    assert recorded_answer_path("cell/7 a") == "/v1/requests/cell%2F7%20a"


def test_the_fallback_helper_reports_each_try(client):
    tries = []

    def try_pick(grasp):
        tries.append(grasp)
        return len(tries) == 2  # a failure, then a success

    outcome = pick_with_fallback(client, DEPTH_MM, INTRINSICS, T_BASE_CAM, top_k=3,
                                 policy="analytic", try_pick=try_pick, report=True,
                                 robot="cell-9")
    assert outcome.succeeded and outcome.requests == 1
    stats = client.feedback_stats()
    assert (stats.total, stats.successes) == (2, 1)
    assert [(r.rank, r.total, r.successes) for r in stats.by_rank] == [(0, 1, 0), (1, 1, 1)]
    last = client.recorded(outcome.last_result.request_id)
    assert [(f.rank, f.outcome, f.robot) for f in last.feedback] == [
        (0, "failure", "cell-9"), (1, "success", "cell-9")]


def test_without_report_the_fallback_helper_reports_nothing(client):
    pick_with_fallback(client, DEPTH_MM, INTRINSICS, T_BASE_CAM, top_k=2, policy="analytic",
                       try_pick=lambda grasp: False, max_attempts=2)
    assert client.feedback_stats().total == 0


def test_async_report_and_fallback(app):
    async def run():
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app)
            async with AsyncGraspClient("http://grasp.test", transport=transport) as client:
                result = await client.predict(DEPTH_MM, INTRINSICS, T_BASE_CAM, top_k=2,
                                              policy="analytic")
                created = await client.report(result, 0, success=True)
                outcome = await apick_with_fallback(
                    client, DEPTH_MM, INTRINSICS, T_BASE_CAM, top_k=3, policy="analytic",
                    try_pick=lambda grasp: asyncio.sleep(0, result=False), max_attempts=2,
                    report=True)
                stats = await client.feedback_stats()
                recorded = await client.recorded(result.request_id)
        return created, outcome, stats, recorded

    created, outcome, stats, recorded = asyncio.run(run())
    assert created.outcome == "success"
    assert outcome.reason == "max_attempts"
    assert (stats.total, stats.successes) == (3, 1)
    assert recorded.feedback[0].feedback_id == created.feedback_id
