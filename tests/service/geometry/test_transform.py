"""Rigid-transform validation and application."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.errors import InvalidFieldError
from service.geometry.synthetic import random_rigid_transform
from service.geometry.transform import (
    invert_rigid,
    is_identity,
    transform_directions,
    transform_points,
    validate_rigid,
)


def random_rigid(seed: int) -> np.ndarray:
    return random_rigid_transform(np.random.default_rng(seed))


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_validate_rigid_accepts_rotations_and_returns_float64(seed: int) -> None:
    T = random_rigid(seed)
    out = validate_rigid(T.tolist())
    assert out.dtype == np.float64 and out.shape == (4, 4)
    np.testing.assert_allclose(out, T, atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(1.01, 10.0))
def test_validate_rigid_rejects_scaled_rotation(seed: int, scale: float) -> None:
    T = random_rigid(seed)
    T[:3, :3] *= scale
    with pytest.raises(InvalidFieldError, match="orthonormal") as info:
        validate_rigid(T)
    assert info.value.field == "camera_to_base"


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(0, 2))
def test_validate_rigid_rejects_reflection(seed: int, axis: int) -> None:
    T = random_rigid(seed)
    T[:3, axis] = -T[:3, axis]
    with pytest.raises(InvalidFieldError, match=r"reflection \(det = -1\)"):
        validate_rigid(T)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_validate_rigid_rejects_non_finite(bad: float) -> None:
    T = np.eye(4)
    T[1, 3] = bad
    with pytest.raises(InvalidFieldError, match="finite"):
        validate_rigid(T, field="extrinsics")


@pytest.mark.parametrize("row", [[0, 0, 0, 2], [0.1, 0, 0, 1], [0, 0, 0, 0]])
def test_validate_rigid_rejects_bad_last_row(row: list[float]) -> None:
    T = np.eye(4)
    T[3] = row
    with pytest.raises(InvalidFieldError, match="last row"):
        validate_rigid(T)


def test_validate_rigid_rejects_wrong_shape() -> None:
    with pytest.raises(InvalidFieldError, match="4x4"):
        validate_rigid(np.eye(3))


def test_validate_rigid_snaps_small_calibration_noise_to_a_rotation() -> None:
    T = random_rigid(3)
    T[:3, :3] += 1e-5
    R = validate_rigid(T)[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)


def test_transforms_apply_rotation_and_translation() -> None:
    T = random_rigid(7)
    p = np.random.default_rng(0).normal(size=(5, 3))
    np.testing.assert_allclose(transform_points(T, p), (T @ np.c_[p, np.ones(5)].T).T[:, :3])
    np.testing.assert_allclose(transform_directions(T, p), p @ T[:3, :3].T)
    np.testing.assert_allclose(transform_points(invert_rigid(T), transform_points(T, p)), p)
    assert transform_points(T, p.astype(np.float32)).dtype == np.float32


def test_is_identity() -> None:
    assert is_identity(np.eye(4))
    T = np.eye(4)
    T[0, 3] = 1e-3
    assert not is_identity(T)
