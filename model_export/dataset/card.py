"""The dataset card ``dataset.json``, built from per-shard summaries.

Every shard ``<split>/shard-<k>.npz`` has a sidecar ``<split>/shard-<k>.json`` with its
scene count, label histograms and positive counts, and the generator settings. The card
is the merge of all sidecars under a dataset folder, so datasets generated in parts
(``--shard I/N`` on several processes or machines, copied into one folder) get a correct
card from ``suction-grasp synth --merge DIR`` (or ``build_card``), and a loader can
rebuild it when it is missing.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from model_export.dataset.record import SceneRecord
from model_export.dataset.splits import SPLITS

CARD_FILE = "dataset.json"
#: Quality histogram bin edges (10 bins of 0.1 on [0, 1]).
HISTOGRAM_EDGES = tuple(round(0.1 * i, 1) for i in range(11))
#: Settings every shard of one dataset must share.
SHARED_KEYS = (
    "generator_version", "seed", "num_points", "cup_radius_m", "positive_threshold",
    "preprocess", "kind", "catalog_seed", "split_seed", "held_out_families", "num_scenes",
    "scenes_per_shard", "image_width",
)


def _histogram(values: np.ndarray) -> list[int]:
    counts, _ = np.histogram(np.clip(values, 0.0, 1.0), bins=np.array(HISTOGRAM_EDGES))
    return counts.astype(int).tolist()


def shard_summary(records: list[SceneRecord], settings: dict, split: str, shard: int) -> dict:
    """The sidecar of one shard: its statistics plus the generator ``settings``."""
    quality = np.concatenate([r.quality for r in records]) if records else np.zeros(0)
    on_obj = (
        np.concatenate([r.instance_ids >= 0 for r in records]) if records else np.zeros(0, bool)
    )
    threshold = float(settings["positive_threshold"])
    kinds: dict[str, int] = {}
    for r in records:
        key = f"{r.meta.get('kind')}/{r.meta.get('support')}"
        kinds[key] = kinds.get(key, 0) + 1
    return {
        "split": split,
        "shard": shard,
        "scene_indices": [int(r.meta["index"]) for r in records],
        "num_scenes": len(records),
        "num_points": int(quality.size),
        "num_object_points": int(on_obj.sum()),
        "num_positive": int(np.sum(quality >= threshold)),
        "histogram_all": _histogram(quality),
        "histogram_objects": _histogram(quality[on_obj]),
        "scene_kinds": kinds,
        "settings": settings,
    }


def sidecars(root: Path) -> list[dict]:
    """Every shard sidecar under ``root``, sorted by (split, shard)."""
    out = []
    for split in SPLITS:
        for path in sorted((Path(root) / split).glob("shard-*.json")):
            out.append(json.loads(path.read_text()))
    return out


def build_card(root: Path, write: bool = True) -> dict:
    """Merge the sidecars under ``root`` into the card (and write ``dataset.json``).

    Raises ``ValueError`` when shards disagree on a generator setting (parts of
    different datasets mixed in one folder) or a scene index appears twice.
    """
    parts = sidecars(root)
    if not parts:
        raise ValueError(f"no shards under {root}")
    settings = parts[0]["settings"]
    for p in parts[1:]:
        for key in SHARED_KEYS:
            if p["settings"].get(key) != settings.get(key):
                raise ValueError(
                    f"shard {p['split']}/{p['shard']} has {key}={p['settings'].get(key)!r}, "
                    f"others {settings.get(key)!r}: not one dataset"
                )
    seen: set[int] = set()
    splits = {}
    for split in SPLITS:
        mine = [p for p in parts if p["split"] == split]
        hist_all = np.zeros(len(HISTOGRAM_EDGES) - 1, int)
        hist_obj = np.zeros(len(HISTOGRAM_EDGES) - 1, int)
        kinds: dict[str, int] = {}
        for p in mine:
            dup = seen.intersection(p["scene_indices"])
            if dup:
                raise ValueError(f"scene indices {sorted(dup)[:5]} appear in two shards")
            seen.update(p["scene_indices"])
            hist_all += p["histogram_all"]
            hist_obj += p["histogram_objects"]
            for k, v in p["scene_kinds"].items():
                kinds[k] = kinds.get(k, 0) + v
        n_points = sum(p["num_points"] for p in mine)
        n_obj = sum(p["num_object_points"] for p in mine)
        n_pos = sum(p["num_positive"] for p in mine)
        splits[split] = {
            "num_scenes": sum(p["num_scenes"] for p in mine),
            "num_shards": len(mine),
            "shards": [f"{split}/shard-{p['shard']:05d}.npz" for p in mine],
            "num_points": n_points,
            "num_object_points": n_obj,
            "positive_fraction": n_pos / n_points if n_points else 0.0,
            "positive_fraction_objects": n_pos / n_obj if n_obj else 0.0,
            "quality_histogram": {"edges": list(HISTOGRAM_EDGES), "all": hist_all.tolist(),
                                  "objects": hist_obj.tolist()},
            "scene_kinds": dict(sorted(kinds.items())),
        }
    card = {
        "name": "suction-grasp synthetic scenes",
        **{k: settings[k] for k in sorted(settings)},
        "code_revisions": sorted({p.get("code_revision") or "unknown" for p in parts}),
        "complete": len(seen) == settings["num_scenes"],
        "num_scenes_present": len(seen),
        "splits": splits,
        "schema": "docs/DATASET.md",
    }
    if write:
        (Path(root) / CARD_FILE).write_text(json.dumps(card, indent=1, sort_keys=True) + "\n")
    return card
