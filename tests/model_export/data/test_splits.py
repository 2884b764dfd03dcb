"""Object splits: disjoint by object, held-out families only in val/test, recorded."""

from __future__ import annotations

import json

import pytest

from model_export.dataset.splits import (
    DEFAULT_HELD_OUT_FAMILIES,
    SPLITS,
    ObjectSplit,
    build_object_split,
    scene_split,
    split_scene_indices,
)
from model_export.objects.meshes import REAL_MESHES
from model_export.objects.procedural import FAMILIES


@pytest.fixture(scope="module")
def split() -> ObjectSplit:
    return build_object_split(REAL_MESHES)


def test_splits_are_disjoint_by_object_and_cover_the_catalogue(split):
    sets = [set(split.pool(s)) for s in SPLITS]
    assert not (sets[0] & sets[1]) and not (sets[0] & sets[2]) and not (sets[1] & sets[2])
    assert sum(len(s) for s in sets) == len(split.families)
    for s in SPLITS:
        assert len(split.pool(s)) == len(sets[SPLITS.index(s)])  # no duplicates


def test_a_whole_family_is_held_out_of_training(split):
    assert DEFAULT_HELD_OUT_FAMILIES
    train_families = {split.families[o] for o in split.pool("train")}
    for family in DEFAULT_HELD_OUT_FAMILIES:
        assert family not in train_families
        assert any(split.families[o] == family for o in split.pool("val"))
        assert any(split.families[o] == family for o in split.pool("test"))
    # Every other family trains, and has unseen objects in val and test.
    for family in set(FAMILIES) - set(DEFAULT_HELD_OUT_FAMILIES):
        for s in SPLITS:
            assert any(split.families[o] == family for o in split.pool(s)), (family, s)


def test_real_meshes_are_split_too(split):
    ycb = {s: [o for o in split.pool(s) if o.startswith("ycb/")] for s in SPLITS}
    assert all(ycb[s] for s in SPLITS)


def test_split_is_stable_and_survives_json(split, tmp_path):
    again = build_object_split(REAL_MESHES)
    assert again.objects == split.objects
    split.write(tmp_path)
    back = ObjectSplit.from_json(json.loads((tmp_path / "split.json").read_text()))
    assert back.objects == split.objects and back.families == split.families
    other = build_object_split(REAL_MESHES, split_seed=split.split_seed + 1)
    assert other.objects != split.objects


def test_unknown_held_out_family_is_refused():
    with pytest.raises(ValueError):
        build_object_split((), held_out_families=("teapot",))


def test_scene_split_is_80_10_10_and_indexes_locally():
    names = [scene_split(i)[0] for i in range(1000)]
    assert names.count("train") == 800 and names.count("val") == 100
    for s in SPLITS:
        indices = split_scene_indices(1000, s)
        assert [scene_split(i)[1] for i in indices] == list(range(len(indices)))
