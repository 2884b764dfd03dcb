"""``ShardDataset``: random access to the scenes of one split of a generated dataset."""

from __future__ import annotations

import json
from collections import OrderedDict
from pathlib import Path

import numpy as np

from model_export.dataset.card import CARD_FILE, build_card
from model_export.dataset.record import IMAGE_FIELDS, POINT_FIELDS, SceneRecord
from model_export.dataset.shards import optional_arrays
from model_export.dataset.splits import SPLITS

#: Open shard files kept per dataset object.
_OPEN_SHARDS = 4


class ShardDataset:
    """Scenes of ``split`` under ``root`` (a folder written by ``suction-grasp synth``).

    ``card`` is the parsed ``dataset.json`` (rebuilt in memory from the shard sidecars
    when the file is missing or lists fewer scenes than the sidecars hold). Items are
    ``SceneRecord``s in (shard, position) order; each access reads only that scene's
    arrays from its shard.
    """

    def __init__(self, root: str | Path, split: str):
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        self.root = Path(root)
        self.split = split
        card_path = self.root / CARD_FILE
        card = json.loads(card_path.read_text()) if card_path.is_file() else None
        fresh = build_card(self.root, write=False)
        if card is None or card.get("num_scenes_present") != fresh["num_scenes_present"]:
            card = fresh
        self.card = card
        self._index: list[tuple[Path, int]] = []
        for rel in card["splits"][split]["shards"]:
            path = self.root / rel
            meta = json.loads(path.with_suffix(".json").read_text())
            self._index.extend((path, j) for j in range(meta["num_scenes"]))
        self._open: OrderedDict[Path, tuple[np.lib.npyio.NpzFile, list[dict]]] = OrderedDict()

    @property
    def num_points(self) -> int:
        return int(self.card["num_points"])

    def __len__(self) -> int:
        return len(self._index)

    def _npz(self, path: Path):
        """The open shard and its parsed scene metadata (a few shards kept open)."""
        entry = self._open.get(path)
        if entry is None:
            npz = np.load(path, allow_pickle=False)
            scenes = json.loads(npz["meta"].tobytes().decode("utf-8"))["scenes"]
            entry = (npz, scenes)
            self._open[path] = entry
            if len(self._open) > _OPEN_SHARDS:
                _, (old, _) = self._open.popitem(last=False)
                old.close()
        else:
            self._open.move_to_end(path)
        return entry

    def __getitem__(self, i: int) -> SceneRecord:
        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} scenes")
        path, j = self._index[i]
        npz, scenes = self._npz(path)
        arrays = {name: npz[f"{j:04d}/{name}"] for name in (*IMAGE_FIELDS, *POINT_FIELDS)}
        arrays.update(optional_arrays(npz, j))
        scene = scenes[j]
        return SceneRecord(
            **arrays, object_ids=list(scene["object_ids"]), scene_id=scene["scene_id"],
            meta=scene["meta"],
        )

    def close(self) -> None:
        for npz, _ in self._open.values():
            npz.close()
        self._open.clear()

    def __del__(self) -> None:
        self.close()
