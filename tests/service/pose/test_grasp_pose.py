"""Tool frame, quaternion and pre-grasp of API.md."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from service.pose.grasp_pose import (
    grasp_quaternions,
    pregrasp_position,
    quaternion_to_rotation,
    rotation_to_quaternion,
    tool_rotations,
)

unit_vectors = st.tuples(
    st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)
).filter(lambda v: np.linalg.norm(v) > 1e-3)


@settings(max_examples=200, deadline=None)
@given(unit_vectors)
def test_quaternions_are_unit_and_their_z_axis_is_the_approach(v: tuple[float, ...]) -> None:
    approach = np.asarray(v) / np.linalg.norm(v)
    q = grasp_quaternions(approach[None])[0]
    assert abs(np.linalg.norm(q) - 1) < 1e-12 and q[3] >= 0
    R = quaternion_to_rotation(q[None])[0]
    np.testing.assert_allclose(R[:, 2], approach, atol=1e-9)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) > 0


@settings(max_examples=200, deadline=None)
@given(unit_vectors)
def test_tool_x_is_the_reference_x_made_orthogonal(v: tuple[float, ...]) -> None:
    approach = np.asarray(v) / np.linalg.norm(v)
    R = tool_rotations(approach[None])[0]
    ref = np.array([1.0, 0, 0]) if abs(approach[0]) <= 0.999 else np.array([0, 1.0, 0])
    x = ref - (ref @ approach) * approach
    np.testing.assert_allclose(R[:, 0], x / np.linalg.norm(x), atol=1e-9)
    np.testing.assert_allclose(R[:, 1], np.cross(R[:, 2], R[:, 0]), atol=1e-12)


def test_straight_down_grasp_has_the_textbook_quaternion() -> None:
    # z = -z_base, x = +x_base, y = z cross x = -y_base: a rotation of pi about x.
    q = grasp_quaternions(np.array([[0.0, 0.0, -1.0]]))[0]
    np.testing.assert_allclose(q, [1.0, 0.0, 0.0, 0.0], atol=1e-12)


def test_approach_along_x_uses_the_reference_y() -> None:
    R = tool_rotations(np.array([[1.0, 0.0, 0.0]]))[0]
    np.testing.assert_allclose(R[:, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 1], [0, 0, 1], atol=1e-12)


def test_rotation_quaternion_round_trip_on_random_rotations() -> None:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(500, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    np.testing.assert_allclose(rotation_to_quaternion(quaternion_to_rotation(q)), q, atol=1e-9)


def test_pregrasp_is_back_along_the_approach() -> None:
    p = pregrasp_position(np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.0, -2.0]), 0.05)
    np.testing.assert_allclose(p, [0.1, 0.2, 0.35])
