"""Farthest point sampling."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.geometry.sampling import farthest_point_sampling, fps_with_padding


def assert_is_greedy_fps(points: np.ndarray, order: np.ndarray) -> None:
    """Each pick is (within float32 rounding) a farthest point from those before it."""
    p = points.astype(np.float64)
    for i in range(1, len(order)):
        d = np.min(np.linalg.norm(p[:, None] - p[order[:i]][None], axis=2), axis=1)
        assert d[order[i]] >= d.max() * (1 - 1e-5)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 200), st.data())
def test_fps_prefix_property(seed: int, num: int, data: st.DataObject) -> None:
    points = np.random.default_rng(seed).normal(size=(num, 3)).astype(np.float32)
    n = data.draw(st.integers(1, num))
    k = data.draw(st.integers(1, n))
    start = data.draw(st.integers(0, num - 1))
    full = farthest_point_sampling(points, n, start_index=start)
    np.testing.assert_array_equal(full[:k], farthest_point_sampling(points, k, start_index=start))


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_fps_matches_a_slow_reference_and_selects_distinct_points(seed: int) -> None:
    points = np.random.default_rng(seed).uniform(size=(120, 3)).astype(np.float32)
    out = farthest_point_sampling(points, 40, start_index=5)
    assert out.dtype == np.int64
    assert len(set(out.tolist())) == 40
    assert out[0] == 5
    assert_is_greedy_fps(points, out)


def test_fps_second_point_is_the_farthest_from_the_first() -> None:
    points = np.array([[0, 0, 0], [1, 0, 0], [5, 0, 0], [2, 0, 0]], np.float32)
    assert farthest_point_sampling(points, 3).tolist() == [0, 2, 3]


def test_fps_rejects_more_samples_than_points() -> None:
    with pytest.raises(ValueError):
        farthest_point_sampling(np.zeros((3, 3)), 4)


def test_padding_repeats_the_fps_order_cyclically() -> None:
    points = np.random.default_rng(1).normal(size=(5, 3))
    out = fps_with_padding(points, 12, np.random.default_rng(0))
    assert len(out) == 12
    np.testing.assert_array_equal(out[5:10], out[:5])
    assert sorted(out[:5].tolist()) == [0, 1, 2, 3, 4]
    assert fps_with_padding(np.zeros((0, 3)), 8).shape == (0,)
