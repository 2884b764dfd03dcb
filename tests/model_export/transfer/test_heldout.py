"""The held-out real meshes are whole objects the bundled model never trained on."""

from __future__ import annotations

import pytest

from model_export.dataset.splits import build_object_split
from model_export.objects.meshes import REAL_MESHES, available_real_meshes
from model_export.transfer.heldout import held_out_real_meshes, model_split_seed
from service.models import bundled_model_dir

pytestmark = pytest.mark.realdata


def test_the_bundled_model_card_names_its_split_seed():
    model = bundled_model_dir()
    assert model is not None
    assert model_split_seed(model) == 7


def test_held_out_meshes_exclude_every_training_object(mesh_dir):
    held_out = held_out_real_meshes(mesh_dir, 7)
    split = build_object_split(available_real_meshes(mesh_dir), split_seed=7)
    assert held_out, "the split holds some real meshes out"
    assert not set(held_out) & set(split.pool("train"))
    # Val and test real meshes, nothing else: whole scanned objects, no procedural ids.
    real = {s.object_id for s in REAL_MESHES}
    assert set(held_out) <= real
    assert set(held_out) == {o for o in split.pool("val") + split.pool("test") if o in real}


def test_another_split_seed_holds_out_other_objects(mesh_dir):
    assert held_out_real_meshes(mesh_dir, 7) != held_out_real_meshes(mesh_dir, 8)
