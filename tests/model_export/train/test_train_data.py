import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from model_export.config import DataConfig
from model_export.train_data import (
    CachedPoints,
    ConcatScenes,
    ProceduralScenes,
    centres_of_mass,
    collate,
    draw_candidates,
    procedural_box_scene,
)
from service.geometry.sampling import farthest_point_sampling


def test_procedural_scene_is_in_farthest_point_order_with_positives_on_the_top_face():
    scene = procedural_box_scene(256, seed=0, index=3)
    assert scene.points_base_m.shape == (256, 3) and scene.points_base_m.dtype == np.float32
    # Re-running FPS from the same start on the ordered cloud reproduces the order.
    order = farthest_point_sampling(scene.points_base_m, 256, start_index=0)
    np.testing.assert_array_equal(order, np.arange(256))
    positives = scene.quality >= 0.5
    assert positives.any() and (~positives).any()
    top = scene.points_base_m[:, 2].max()
    assert np.allclose(scene.points_base_m[positives, 2], top, atol=1e-5)
    assert np.allclose(np.linalg.norm(scene.normals_base, axis=1), 1.0, atol=1e-5)


def test_collate_rotation_moves_points_and_normals_together_and_keeps_labels():
    scene = procedural_box_scene(128, seed=1, index=0)
    plain = collate([scene], 0.5)
    rotated = collate([scene], 0.5, np.random.default_rng(0), DataConfig(augment_rotate_z=True))
    assert not np.allclose(plain.points.numpy(), rotated.points.numpy())
    np.testing.assert_array_equal(plain.labels.numpy(), rotated.labels.numpy())
    # Rotation about z: heights and the normals' z components stay.
    np.testing.assert_allclose(plain.points[..., 2], rotated.points[..., 2], atol=1e-6)
    np.testing.assert_allclose(plain.normals[..., 2], rotated.normals[..., 2], atol=1e-6)
    d_plain = np.linalg.norm(plain.points[0, 0] - plain.points[0, 1])
    d_rot = np.linalg.norm(rotated.points[0, 0] - rotated.points[0, 1])
    assert d_plain == pytest.approx(d_rot, abs=1e-6)


def test_collate_centre_of_mass_offsets_follow_the_augmented_points():
    scene = procedural_box_scene(128, seed=1, index=2)
    com = centres_of_mass(scene)
    assert com is not None and com.shape == (1, 3)
    for rng, data in ((None, None), (np.random.default_rng(3), DataConfig(augment_rotate_z=True))):
        batch = collate([scene], 0.5, rng, data)
        assert batch.com_offset is not None and batch.com_mask is not None
        mask = batch.com_mask[0].numpy()
        np.testing.assert_array_equal(mask, scene.instance_ids >= 0)
        assert np.all(batch.com_offset[0].numpy()[~mask] == 0.0)
        # Every box point plus its offset lands on one point: the box's (moved) centre,
        # which a rotation about z leaves at the box's half height.
        ends = (batch.points[0] + batch.com_offset[0]).numpy()[mask]
        np.testing.assert_allclose(ends, np.broadcast_to(ends[0], ends.shape), atol=1e-5)
        assert ends[0, 2] == pytest.approx(scene.meta["box_size_m"][2] / 2, abs=1e-6)
    # A scene that records no centres gives no target.
    bare = CachedPoints(ProceduralScenes(1, 64, seed=0), 0)[0]
    bare.com_base_m = None
    bare_batch = collate([bare], 0.5)
    assert bare_batch.com_offset is None and bare_batch.com_mask is None


@settings(max_examples=25, deadline=None)
@given(positives=st.integers(0, 20), count=st.integers(1, 16), seed=st.integers(0, 1000))
def test_draw_candidates_balances_classes_when_both_exist(positives, count, seed):
    labels = np.zeros(40, bool)
    labels[:positives] = True
    picks = draw_candidates(labels, count, np.random.default_rng(seed))
    assert picks.shape == (count,) and ((picks >= 0) & (picks < 40)).all()
    n_pos = int(labels[picks].sum())
    if positives == 0:
        assert n_pos == 0
    else:
        assert n_pos == count // 2 or (count == 1 and n_pos == 0)


def test_cached_points_serves_the_same_arrays_without_rereading():
    source = ProceduralScenes(3, 64, seed=0)
    cached = CachedPoints(source, capacity=2)
    first = cached[1]
    assert cached[1] is first
    np.testing.assert_array_equal(first.points_base_m, source[1].points_base_m)
    cached[0]
    assert cached[2] is not cached[2]  # beyond capacity: built again each time
    assert cached.card == source.card and len(cached) == 3


def test_concatenated_sources_read_in_order_and_must_agree_on_their_settings():
    a, b = ProceduralScenes(3, 64, seed=0), ProceduralScenes(2, 64, seed=1)
    both = ConcatScenes([a, b])
    assert len(both) == 5 and both.card is a.card
    assert [both[i].scene_id for i in range(5)] == [
        *(a[i].scene_id for i in range(3)), *(b[i].scene_id for i in range(2))]
    with pytest.raises(IndexError):
        both[5]
    with pytest.raises(ValueError, match="num_points"):
        ConcatScenes([a, ProceduralScenes(2, 128, seed=1)])
    with pytest.raises(ValueError, match="positive_threshold"):
        ConcatScenes([a, ProceduralScenes(2, 64, seed=1, threshold=0.7)])
