"""The real meshes a bundled model never saw in training.

The object split is deterministic (``dataset.splits.build_object_split``: split seed,
catalogue, the real meshes available); the split seed a model was trained with is on
its model card ("split seed N"). Held out = every available real mesh that is not in
that split's training pool (its val and test objects): whole objects, never a variant
of a training family, since real meshes are split per object.
"""

from __future__ import annotations

import re
from pathlib import Path

from model_export.dataset.splits import DEFAULT_SPLIT_SEED, build_object_split
from model_export.objects.meshes import available_real_meshes

#: Model card file of a bundle, and how it names the dataset's split seed.
MODEL_CARD_FILE = "MODEL_CARD.md"
_SPLIT_SEED = re.compile(r"split seed (\d+)")


def model_split_seed(model_dir: Path) -> int:
    """The split seed on the bundle's model card, else the generator's default."""
    card = Path(model_dir) / MODEL_CARD_FILE
    if card.is_file():
        found = _SPLIT_SEED.search(card.read_text())
        if found:
            return int(found.group(1))
    return DEFAULT_SPLIT_SEED


def held_out_real_meshes(mesh_dir: Path, split_seed: int) -> tuple[str, ...]:
    """Ids (sorted) of the real meshes under ``mesh_dir`` outside the training pool of
    the object split with ``split_seed``."""
    specs = available_real_meshes(mesh_dir)
    train = set(build_object_split(specs, split_seed=split_seed).pool("train"))
    return tuple(sorted(s.object_id for s in specs if s.object_id not in train))
