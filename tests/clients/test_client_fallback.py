"""The fallback walk: try grasps best first, re-predict with exclude after failures."""

from __future__ import annotations

import asyncio

import httpx
import numpy as np
import pytest
from _client_fakes import FakeGraspServer, grasp_json, intrinsics_for, predict_json

from clients import AsyncGraspClient, GraspClient, apick_with_fallback, pick_with_fallback
from clients.fallback import FallbackWalker
from clients.types import PredictResult
from service.schemas import PredictResponse

DEPTH = np.full((16, 16), 600, dtype=np.uint16)  # grid of 16 candidates, 4 px apart
INTRINSICS = intrinsics_for(16, 16)
RADIUS_M = 0.01  # the candidates are 0.048 m apart at 0.6 m and fx 50


def _client(server: FakeGraspServer) -> GraspClient:
    return GraspClient("http://svc", transport=httpx.MockTransport(server))


def test_first_grasp_that_holds_ends_the_walk_with_one_request():
    server = FakeGraspServer()
    tried = []
    with _client(server) as client:
        outcome = pick_with_fallback(client, DEPTH, INTRINSICS, top_k=3,
                                     try_pick=lambda g: tried.append(g) or len(tried) == 2)
    assert outcome.succeeded and outcome.reason == "picked"
    assert outcome.grasp == tried[1] and [g.rank for g in tried] == [0, 1]
    assert outcome.requests == 1 and len(outcome.failures) == 1


def test_exhausted_list_is_re_asked_with_exclude_around_every_failure():
    server = FakeGraspServer()
    tried = []
    with _client(server) as client:
        outcome = pick_with_fallback(client, DEPTH, INTRINSICS, top_k=2,
                                     exclude_radius_m=RADIUS_M,
                                     try_pick=lambda g: tried.append(g) or len(tried) == 5)
    assert outcome.succeeded and outcome.requests == 3
    assert [len(b.exclude) for b in server.bodies] == [0, 2, 4]
    failed = [g.position for g in outcome.failures]
    sent = [e.position for e in server.bodies[2].exclude]
    np.testing.assert_allclose(sent, failed)
    assert all(e.radius == RADIUS_M for e in server.bodies[2].exclude)
    # No failed spot was ever tried twice.
    positions = [tuple(g.position) for g in tried]
    assert len(set(positions)) == len(positions)


def test_reask_after_each_failure_predicts_again_every_time():
    server = FakeGraspServer()
    with _client(server) as client:
        outcome = pick_with_fallback(client, DEPTH, INTRINSICS, top_k=5, exclude_radius_m=RADIUS_M,
                                     reask_after_each_failure=True, max_attempts=3,
                                     try_pick=lambda g: False)
    assert not outcome.succeeded and outcome.reason == "max_attempts"
    assert outcome.requests == 3 and [len(b.exclude) for b in server.bodies] == [0, 1, 2]
    assert len(outcome.exclude) == 3


def test_the_callers_exclude_regions_are_kept():
    server = FakeGraspServer()
    with _client(server) as client:
        pick_with_fallback(client, DEPTH, INTRINSICS, top_k=1, exclude_radius_m=RADIUS_M,
                           exclude=[([9.0, 9.0, 9.0], 0.1)], max_attempts=2,
                           try_pick=lambda g: False)
    assert [e.position for e in server.bodies[1].exclude][0] == [9.0, 9.0, 9.0]
    assert len(server.bodies[1].exclude) == 2


def test_walk_ends_when_the_service_has_nothing_left():
    server = FakeGraspServer()
    with _client(server) as client:
        outcome = pick_with_fallback(client, DEPTH, INTRINSICS, top_k=10,
                                     exclude_radius_m=RADIUS_M, max_attempts=100,
                                     try_pick=lambda g: False)
    assert outcome.reason == "no_grasps" and len(outcome.attempts) == 16
    assert outcome.requests == 3  # 10, then the other 6, then none


def test_max_requests_bounds_the_predictions():
    server = FakeGraspServer()
    with _client(server) as client:
        outcome = pick_with_fallback(client, DEPTH, INTRINSICS, top_k=1, max_requests=2,
                                     exclude_radius_m=RADIUS_M, try_pick=lambda g: False)
    assert outcome.reason == "max_requests" and outcome.requests == 2


def test_a_fresh_frame_is_captured_for_every_prediction():
    server = FakeGraspServer()
    frames = []

    def capture():
        frames.append(DEPTH.copy())
        return frames[-1]

    with _client(server) as client:
        pick_with_fallback(client, capture, INTRINSICS, top_k=1, max_attempts=3,
                           exclude_radius_m=RADIUS_M, try_pick=lambda g: False)
    assert len(frames) == 3


def test_grasps_inside_a_failed_region_are_skipped_even_if_the_server_returns_them():
    walker = FallbackWalker(exclude_radius_m=0.05)

    def result(*positions):
        grasps = [grasp_json(i, 0.9, p, (0, 0)) for i, p in enumerate(positions)]
        return PredictResult(PredictResponse.model_validate(predict_json(grasps)))

    walker.accept(result([0, 0, 1], [0.2, 0, 1]))
    first = walker.next_grasp()
    walker.record(first, False)
    walker.record(walker.next_grasp(), False)
    assert walker.needs_prediction()
    walker.accept(result([0.01, 0, 1], [0.5, 0, 1]))  # the first is inside a failed sphere
    assert walker.next_grasp().position == [0.5, 0, 1]


@pytest.mark.parametrize("kwargs", [{"exclude_radius_m": 0}, {"max_attempts": 0},
                                    {"max_requests": 0}])
def test_walker_rejects_nonsense_limits(kwargs):
    with pytest.raises(ValueError):
        FallbackWalker(**kwargs)


def test_async_walk_with_a_coroutine_try_pick():
    async def run():
        server = FakeGraspServer()
        tried = []

        async def try_pick(grasp):
            tried.append(grasp)
            await asyncio.sleep(0)
            return len(tried) == 3

        async with AsyncGraspClient("http://svc", transport=httpx.MockTransport(server)) as client:
            outcome = await apick_with_fallback(client, DEPTH, INTRINSICS, top_k=2,
                                                exclude_radius_m=RADIUS_M, try_pick=try_pick)
        return server, outcome

    server, outcome = asyncio.run(run())
    assert outcome.succeeded and outcome.requests == 2
    assert [len(b.exclude) for b in server.bodies] == [0, 2]
