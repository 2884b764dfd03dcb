"""Shards: reproducible bytes, loader round trip, sharded = unsharded, the card."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from model_export.dataset import SceneRecord, ShardDataset
from model_export.dataset.card import CARD_FILE, build_card
from model_export.dataset.generate import SynthConfig
from model_export.dataset.shards import read_shard, write_shard
from model_export.dataset.splits import SPLITS, ObjectSplit
from model_export.dataset.writer import plan_units, run_synth, select_units
from model_export.scenes.cameras import PRINCIPAL_JITTER_PX
from service.geometry.preprocess import PreprocessParams

NUM_POINTS = 256
CONFIG = SynthConfig(
    seed=11, num_scenes=10, kind="mixed", num_points=NUM_POINTS,
    preprocess=PreprocessParams(num_points=NUM_POINTS), scenes_per_shard=3, image_width=160,
)


def _hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.glob("*/shard-*.npz"))
    }


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "full"
    run_synth(CONFIG, out, mesh_dir=None, progress=False)
    return out


def test_same_seed_gives_the_same_bytes(dataset, tmp_path):
    again = tmp_path / "again"
    run_synth(CONFIG, again, mesh_dir=None, progress=False)
    assert _hashes(again) == _hashes(dataset)
    assert len(_hashes(dataset)) == len(plan_units(CONFIG.num_scenes, CONFIG.scenes_per_shard))


def test_other_seed_gives_other_scenes(dataset, tmp_path):
    other = tmp_path / "other"
    cfg = SynthConfig(**{**CONFIG.__dict__, "seed": 12, "num_scenes": 1})
    run_synth(cfg, other, mesh_dir=None, progress=False)
    a = ShardDataset(dataset, "train")[0]
    b = ShardDataset(other, "train")[0]
    assert not np.array_equal(a.points_base_m, b.points_base_m)


@pytest.mark.slow
def test_two_shards_and_workers_make_the_unsharded_dataset(dataset, tmp_path):
    parts = tmp_path / "parts"
    run_synth(CONFIG, parts, mesh_dir=None, shard=(0, 2), progress=False)
    first = set(_hashes(parts))
    assert 0 < len(first) < len(_hashes(dataset))
    # The second part through worker processes: the bytes must not depend on that either.
    run_synth(CONFIG, parts, mesh_dir=None, shard=(1, 2), workers=2, progress=False)
    assert _hashes(parts) == _hashes(dataset)
    card = json.loads((parts / CARD_FILE).read_text())
    assert card["complete"] and card["num_scenes_present"] == CONFIG.num_scenes


def test_shard_selection_partitions_the_plan():
    units = plan_units(1000, 64)
    picked = [u for i in range(3) for u in select_units(units, i, 3)]
    assert sorted(picked, key=units.index) == units
    indices = [i for u in units for i in u.scene_indices]
    assert sorted(indices) == list(range(1000))


def test_loader_round_trips_every_field(dataset):
    total = 0
    for split in SPLITS:
        ds = ShardDataset(dataset, split)
        total += len(ds)
        for i in range(len(ds)):
            rec = ds[i]
            assert isinstance(rec, SceneRecord)
            rec.validate()
            assert rec.num_points == NUM_POINTS == ds.card["num_points"]
            assert rec.meta["split"] == split
            height, width = rec.depth_mm.shape
            assert abs(rec.K[0, 2] - (width - 1) / 2) <= PRINCIPAL_JITTER_PX
            assert abs(rec.K[1, 2] - (height - 1) / 2) <= PRINCIPAL_JITTER_PX
            assert rec.instance_ids.min() >= -1
            assert rec.instance_ids.max() < len(rec.object_ids)
            assert np.all((rec.quality >= 0) & (rec.quality <= 1))
            np.testing.assert_allclose(
                rec.quality, rec.seal * rec.wrench * (~rec.collision), atol=1e-6
            )
            np.testing.assert_allclose(np.linalg.norm(rec.true_normals_base, axis=1), 1, atol=1e-4)
    assert total == CONFIG.num_scenes


def test_write_then_read_is_identity(dataset, tmp_path):
    records = [ShardDataset(dataset, "train")[i] for i in range(2)]
    path = write_shard(tmp_path / "x.npz", records)
    back = read_shard(path)
    for a, b in zip(records, back, strict=True):
        for name, value in a.array_fields().items():
            got = getattr(b, name)
            assert got.dtype == value.dtype
            np.testing.assert_array_equal(got, value)
        assert (a.object_ids, a.scene_id, a.meta) == (b.object_ids, b.scene_id, b.meta)


def test_network_inputs_come_from_the_service_preprocessing(dataset):
    """Points are back-projections of the stored depth at their pixels (same K, T)."""
    rec = ShardDataset(dataset, "train")[0]
    u, v = rec.pixels_uv[:, 0].astype(int), rec.pixels_uv[:, 1].astype(int)
    z = rec.depth_mm[v, u].astype(np.float64) * 1e-3
    K = rec.K
    y = (v - K[1, 2]) / K[1, 1]
    x = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    cam = np.stack([x * z, y * z, z], axis=1)
    base = cam @ rec.T_base_cam[:3, :3].T + rec.T_base_cam[:3, 3]
    np.testing.assert_allclose(base, rec.points_base_m, atol=1e-4)
    # Estimated normals are unit and face the camera.
    to_cam = rec.T_base_cam[:3, 3] - rec.points_base_m
    assert np.mean(np.sum(rec.normals_base * to_cam, axis=1) > 0) > 0.99


def test_card_counts_match_the_shards(dataset):
    card = build_card(dataset, write=False)
    assert card["num_points"] == NUM_POINTS
    assert card["positive_threshold"] == CONFIG.positive_threshold
    assert card["preprocess"] == CONFIG.preprocess.to_dict()
    for split in SPLITS:
        ds = ShardDataset(dataset, split)
        s = card["splits"][split]
        assert s["num_scenes"] == len(ds)
        q = np.concatenate([ds[i].quality for i in range(len(ds))]) if len(ds) else np.zeros(0)
        assert sum(s["quality_histogram"]["all"]) == q.size == s["num_points"]
        if q.size:
            assert s["positive_fraction"] == pytest.approx(
                float(np.mean(q >= CONFIG.positive_threshold))
            )


def test_scenes_use_only_their_split_objects(dataset):
    split = ObjectSplit.from_json(json.loads((dataset / "split.json").read_text()))
    for name in SPLITS:
        ds = ShardDataset(dataset, name)
        pool = set(split.pool(name))
        for i in range(len(ds)):
            assert set(ds[i].object_ids) <= pool


def test_mixing_two_datasets_is_refused(dataset, tmp_path):
    import shutil

    mixed = tmp_path / "mixed"
    shutil.copytree(dataset, mixed)
    other = tmp_path / "o"
    run_synth(SynthConfig(**{**CONFIG.__dict__, "seed": 99, "num_scenes": 1}), other,
              mesh_dir=None, progress=False)
    shutil.copy(other / "train" / "shard-00000.json", mixed / "train" / "shard-00009.json")
    with pytest.raises(ValueError, match="not one dataset"):
        build_card(mixed, write=False)
