"""Train / val / test split by OBJECT (and whole held-out families), recorded in split.json.

Val and test objects never appear in training scenes. Every procedural family except
the held-out ones contributes ``VARIANTS_PER_FAMILY`` objects, of which a fixed share
goes to val and to test; the held-out families (default: ``ring``, the tori) go
entirely to val and test, half each. Real meshes are split per source (ycb,
robosuite, pybullet) the same way. The split depends only on ``split_seed`` and the
catalogue, not on the scene seed, so datasets generated with different seeds share it.

Scenes are assigned to a split by their index (``scene_split``, 80/10/10), then draw
objects only from that split's pool.
"""

from __future__ import annotations

import json
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from model_export.objects.meshes import MeshSpec
from model_export.objects.procedural import FAMILIES, procedural_object_id

SPLITS = ("train", "val", "test")
#: Procedural objects per family.
VARIANTS_PER_FAMILY = 40
#: Share of each (not held out) family's objects given to val and to test.
VAL_OBJECT_FRACTION = 0.125
TEST_OBJECT_FRACTION = 0.125
#: Families seen only in val and test.
DEFAULT_HELD_OUT_FAMILIES = ("ring",)
#: Scenes per split in every cycle of ``SCENE_SPLIT_CYCLE`` consecutive indices (80/10/10).
SCENE_SPLIT_SLOTS = {"train": 8, "val": 1, "test": 1}
SCENE_SPLIT_CYCLE = sum(SCENE_SPLIT_SLOTS.values())
DEFAULT_SPLIT_SEED = 7
SPLIT_FILE = "split.json"


@dataclass(frozen=True)
class ObjectSplit:
    """Object ids per split, with their family; ``held_out_families`` only in val/test."""

    split_seed: int
    catalog_seed: int
    held_out_families: tuple[str, ...]
    objects: dict[str, list[str]]
    families: dict[str, str] = field(default_factory=dict)

    def pool(self, split: str) -> list[str]:
        return self.objects[split]

    def to_json(self) -> dict:
        return {
            "split_seed": self.split_seed,
            "catalog_seed": self.catalog_seed,
            "held_out_families": list(self.held_out_families),
            "objects": {
                s: [{"object_id": o, "family": self.families[o]} for o in self.objects[s]]
                for s in SPLITS
            },
        }

    @classmethod
    def from_json(cls, data: dict) -> ObjectSplit:
        objects = {s: [e["object_id"] for e in data["objects"][s]] for s in SPLITS}
        families = {e["object_id"]: e["family"] for s in SPLITS for e in data["objects"][s]}
        return cls(
            split_seed=int(data["split_seed"]),
            catalog_seed=int(data["catalog_seed"]),
            held_out_families=tuple(data["held_out_families"]),
            objects=objects,
            families=families,
        )

    def write(self, root: Path) -> Path:
        path = Path(root) / SPLIT_FILE
        path.write_text(json.dumps(self.to_json(), indent=1, sort_keys=True) + "\n")
        return path


def _divide(ids: list[str], rng: np.random.Generator, val: float, test: float) -> dict:
    order = [ids[i] for i in rng.permutation(len(ids))]
    n = len(order)
    n_val = max(1, round(n * val)) if n >= 3 else 0
    n_test = max(1, round(n * test)) if n >= 3 else 0
    return {
        "val": order[:n_val],
        "test": order[n_val : n_val + n_test],
        "train": order[n_val + n_test :],
    }


def build_object_split(
    real_meshes: tuple[MeshSpec, ...],
    split_seed: int = DEFAULT_SPLIT_SEED,
    catalog_seed: int = 0,
    held_out_families: tuple[str, ...] = DEFAULT_HELD_OUT_FAMILIES,
    variants_per_family: int = VARIANTS_PER_FAMILY,
) -> ObjectSplit:
    """Split the procedural families and the given real meshes into train/val/test."""
    unknown = set(held_out_families) - set(FAMILIES)
    if unknown:
        raise ValueError(f"held-out families {sorted(unknown)} are not procedural families")
    objects: dict[str, list[str]] = {s: [] for s in SPLITS}
    families: dict[str, str] = {}
    groups: dict[str, list[str]] = {}
    for family in FAMILIES:
        ids = [procedural_object_id(family, i) for i in range(variants_per_family)]
        groups[family] = ids
    for spec in real_meshes:
        groups.setdefault(spec.family, []).append(spec.object_id)
    for group, ids in groups.items():
        for o in ids:
            families[o] = group
        rng = np.random.default_rng([split_seed, zlib.crc32(group.encode("utf-8"))])
        if group in held_out_families:
            parts = _divide(ids, rng, 0.5, 0.5)
            parts["test"] = parts["test"] + parts["train"]
            parts["train"] = []
        else:
            parts = _divide(ids, rng, VAL_OBJECT_FRACTION, TEST_OBJECT_FRACTION)
        for s in SPLITS:
            objects[s].extend(parts[s])
    return ObjectSplit(
        split_seed=split_seed,
        catalog_seed=catalog_seed,
        held_out_families=tuple(held_out_families),
        objects=objects,
        families=families,
    )


def scene_split(scene_index: int) -> tuple[str, int]:
    """The split of scene ``scene_index`` and its index within that split.

    Scenes are dealt by index modulo ``SCENE_SPLIT_CYCLE``: the first ``train`` slots of
    each cycle go to train, the next to val, the rest to test, so every split gets its
    exact share of any contiguous range of indices and the mapping needs no state.
    """
    cycle, slot = divmod(int(scene_index), SCENE_SPLIT_CYCLE)
    start = 0
    for name in SPLITS:
        width = SCENE_SPLIT_SLOTS[name]
        if slot < start + width:
            return name, cycle * width + (slot - start)
        start += width
    raise AssertionError("slots cover the cycle")


def split_scene_indices(num_scenes: int, split: str) -> list[int]:
    """Global scene indices of ``split`` among scenes 0..num_scenes-1, in local order."""
    return [i for i in range(num_scenes) if scene_split(i)[0] == split]
