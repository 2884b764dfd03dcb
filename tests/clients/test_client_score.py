"""The pure core's score requests: queries from points, pixels, positions, approaches."""

from __future__ import annotations

import numpy as np
import pytest

from clients import _core

DEPTH_MM = np.full((6, 8), 800, dtype=np.uint16)
INTRINSICS = {"fx": 10.0, "fy": 10.0, "cx": 3.5, "cy": 2.5, "width": 8, "height": 6}


def test_core_builds_score_points_from_pixels_positions_and_approaches() -> None:
    request = _core.build_score_request(
        DEPTH_MM, INTRINSICS, np.eye(4), [{"pixel": [3, 2]}],
        positions=[[0.0, 0.0, 0.8]], approaches=[[0.0, 0.0, 1.0]], cup_radius=0.012)
    assert [p.pixel for p in request.points] == [[3.0, 2.0], None]
    assert request.points[1].position == [0.0, 0.0, 0.8]
    assert request.points[1].approach == [0.0, 0.0, 1.0]
    assert request.cup_radius == 0.012 and request.top_k is None
    body = _core.encode_score_body(DEPTH_MM, INTRINSICS, None, pixels=[[3, 2]])
    assert b'"top_k"' not in body and b'"policy"' not in body


def test_core_rejects_a_score_request_without_points() -> None:
    with pytest.raises(ValueError, match="points"):
        _core.build_score_request(DEPTH_MM, INTRINSICS, None, [])


def test_core_rejects_approaches_that_do_not_match_the_points() -> None:
    with pytest.raises(ValueError, match="approaches"):
        _core.as_score_points(pixels=[[1, 2], [3, 4]], approaches=[[0, 0, 1]])
