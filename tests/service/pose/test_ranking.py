"""Ranking: exclude, approach cone, min separation, top_k."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from service.pose.ranking import excluded_mask, rank_grasps
from service.types import ExcludeSphere

RNG = np.random.default_rng(0)
POS = RNG.uniform(-0.2, 0.2, size=(300, 3))
APP = -np.c_[RNG.normal(0, 0.5, (300, 2)), np.ones(300)]
APP /= np.linalg.norm(APP, axis=1, keepdims=True)
SCORES = RNG.uniform(size=300)


def test_top_k_returns_the_best_scores_in_order() -> None:
    idx = rank_grasps(POS, APP, SCORES, top_k=10)
    np.testing.assert_array_equal(idx, np.argsort(-SCORES)[:10])


@settings(max_examples=30, deadline=None)
@given(st.floats(0.005, 0.2), st.integers(1, 50))
def test_min_separation_is_honoured(sep: float, top_k: int) -> None:
    idx = rank_grasps(POS, APP, SCORES, top_k=top_k, min_separation_m=sep)
    assert 1 <= len(idx) <= top_k
    d = np.linalg.norm(POS[idx][:, None] - POS[idx][None], axis=2)
    assert np.all(d[~np.eye(len(idx), dtype=bool)] >= sep)
    assert np.all(np.diff(SCORES[idx]) <= 0)
    assert idx[0] == np.argmax(SCORES)


def test_min_separation_is_greedy_in_score_order() -> None:
    pos = np.array([[0, 0, 0], [0.005, 0, 0], [0.02, 0, 0]], float)
    idx = rank_grasps(pos, np.tile([0, 0, -1.0], (3, 1)), [0.9, 0.8, 0.7], top_k=3,
                      min_separation_m=0.01)
    assert idx.tolist() == [0, 2]


def test_exclude_regions_are_honoured() -> None:
    best = int(np.argmax(SCORES))
    spheres = (ExcludeSphere(center_base_m=POS[best], radius_m=0.05),)
    idx = rank_grasps(POS, APP, SCORES, top_k=100, exclude=spheres)
    assert best not in idx
    assert np.all(np.linalg.norm(POS[idx] - POS[best], axis=1) > 0.05)
    assert len(idx) == 100


@settings(max_examples=30, deadline=None)
@given(st.floats(1.0, 90.0))
def test_approach_cone_is_honoured(max_deg: float) -> None:
    idx = rank_grasps(POS, APP, SCORES, top_k=100, max_approach_angle_deg=max_deg)
    angles = np.degrees(np.arccos(np.clip(APP[idx] @ [0, 0, -1.0], -1, 1)))
    assert np.all(angles <= max_deg + 1e-9)
    inside = np.degrees(np.arccos(np.clip(APP @ [0, 0, -1.0], -1, 1))) <= max_deg
    assert len(idx) == min(100, int(inside.sum()))


def test_approach_cone_about_a_custom_axis() -> None:
    app = np.array([[1.0, 0, 0], [0, 0, -1.0]])
    idx = rank_grasps(np.zeros((2, 3)), app, [0.1, 0.9], top_k=2, max_approach_angle_deg=10,
                      approach_axis=np.array([2.0, 0, 0]))
    assert idx.tolist() == [0]


def test_nothing_left_gives_an_empty_ranking() -> None:
    idx = rank_grasps(POS, APP, SCORES, top_k=5,
                      exclude=(ExcludeSphere(center_base_m=np.zeros(3), radius_m=5.0),))
    assert idx.shape == (0,)


def test_excluded_mask_ignores_a_sphere_far_beyond_float_range_of_squares():
    positions = np.array([[0.0, 0.0, 0.5], [0.1, 0.0, 0.5]])
    far = ExcludeSphere(center_base_m=np.array([2.3e217, 0.0, 0.0]), radius_m=1.0)
    near = ExcludeSphere(center_base_m=np.array([0.1, 0.0, 0.5]), radius_m=0.01)
    assert excluded_mask(positions, [far, near]).tolist() == [False, True]
