"""Property tests of small geometric and bookkeeping invariants of the data engine."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from model_export.dataset.splits import SPLITS, scene_split
from model_export.dataset.writer import plan_units, select_units
from model_export.labels.surface import tangent_frames
from model_export.scenes.cameras import look_at_camera
from model_export.scenes.scene import supported

finite = st.floats(-1.0, 1.0, allow_nan=False)


@given(st.tuples(finite, finite, finite).filter(lambda v: np.linalg.norm(v) > 1e-3))
def test_tangent_frames_are_orthonormal_and_right_handed(v):
    n = np.array([v]) / np.linalg.norm(v)
    t1, t2 = tangent_frames(n)
    frame = np.stack([t1[0], t2[0], n[0]])
    np.testing.assert_allclose(frame @ frame.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(frame) > 0


@given(st.tuples(finite, finite, st.floats(0.3, 1.0)), st.floats(-np.pi, np.pi))
def test_look_at_points_the_optical_axis_at_the_target(eye, roll):
    eye = np.array(eye)
    target = np.array([0.05, -0.02, 0.0])
    T = look_at_camera(eye, target, roll)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.isclose(np.linalg.det(R), 1.0)
    axis = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(R[:, 2], axis, atol=1e-9)


@given(st.integers(0, 3000), st.integers(1, 64), st.integers(1, 7))
@settings(max_examples=40)
def test_sharding_covers_every_scene_exactly_once(num_scenes, per_shard, parts):
    units = plan_units(num_scenes, per_shard)
    indices = [i for k in range(parts) for u in select_units(units, k, parts)
               for i in u.scene_indices]
    assert sorted(indices) == list(range(num_scenes))
    for u in units:
        assert len(u.scene_indices) <= per_shard
        assert all(scene_split(i)[0] == u.split for i in u.scene_indices)
        assert u.split in SPLITS


@given(st.tuples(st.integers(-50, 50), st.integers(-50, 50)),
       st.tuples(st.floats(-1, 1), st.floats(-1, 1)))
def test_support_test_is_translation_invariant(com_mm, shift):
    contacts = np.array([[0, 0], [0.03, 0], [0.03, 0.02], [0, 0.02]], float)
    # Half-millimetre offsets keep the centre of mass off the margin's boundary, where
    # rounding alone could flip the answer.
    com = (np.array(com_mm) + 0.5) * 1e-3
    shift = np.array(shift)
    assert supported(com, contacts) == supported(com + shift, contacts + shift)
