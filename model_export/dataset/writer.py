"""Running the generator: work units, sharding across processes, writing shards.

Scene indices 0..N-1 are dealt to splits by ``splits.scene_split``; the scenes of each
split are cut into shards of ``scenes_per_shard`` consecutive split-local indices. One
shard is one work unit; ``--shard I/N`` takes the units u with u % N == I of the fixed
unit list, so N processes (or machines) write disjoint shards whose union is exactly
the unsharded dataset, byte for byte. A unit whose shard and sidecar already exist is
skipped, so an interrupted run resumes.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from model_export.dataset.card import build_card, shard_summary
from model_export.dataset.generate import (
    GENERATOR_VERSION,
    SceneGenerator,
    SynthConfig,
    code_revision,
)
from model_export.dataset.preview import write_preview
from model_export.dataset.record import SceneRecord
from model_export.dataset.shards import write_shard
from model_export.dataset.splits import (
    SPLITS,
    ObjectSplit,
    build_object_split,
    split_scene_indices,
)
from model_export.labels.labeller import GRAVITY_BASE
from model_export.objects.catalog import ObjectCatalog
from model_export.objects.meshes import available_real_meshes
from service.scene.context import CONTEXT_VERSION

logger = logging.getLogger(__name__)

#: Previews written per process when ``preview`` is on.
PREVIEW_SCENES = 8


@dataclass(frozen=True)
class WorkUnit:
    split: str
    shard: int
    scene_indices: tuple[int, ...]

    @property
    def stem(self) -> str:
        return f"{self.split}/shard-{self.shard:05d}"


def plan_units(num_scenes: int, scenes_per_shard: int) -> list[WorkUnit]:
    """All shards of a dataset of ``num_scenes`` scenes, in a fixed order."""
    units = []
    for split in SPLITS:
        indices = split_scene_indices(num_scenes, split)
        for k in range(0, len(indices), scenes_per_shard):
            units.append(WorkUnit(split, k // scenes_per_shard,
                                  tuple(indices[k : k + scenes_per_shard])))
    return units


def select_units(units: list[WorkUnit], shard_index: int, num_shards: int) -> list[WorkUnit]:
    """The units of process ``shard_index`` of ``num_shards``."""
    if not 0 <= shard_index < num_shards:
        raise ValueError(f"shard {shard_index}/{num_shards}: need 0 <= I < N")
    return [u for k, u in enumerate(units) if k % num_shards == shard_index]


def settings_of(config: SynthConfig, split: ObjectSplit) -> dict:
    """What the card records about how the data was made."""
    return {
        "generator_version": GENERATOR_VERSION,
        "seed": config.seed,
        "num_scenes": config.num_scenes,
        "kind": config.kind,
        "num_points": config.num_points,
        "cup_radius_m": config.cup_radius_m,
        "positive_threshold": config.positive_threshold,
        "preprocess": config.preprocess.to_dict(),
        "catalog_seed": split.catalog_seed,
        "split_seed": split.split_seed,
        "held_out_families": list(split.held_out_families),
        "scenes_per_shard": config.scenes_per_shard,
        "image_width": config.image_width,
        "context_version": CONTEXT_VERSION if config.context else None,
        "objects_per_split": {s: len(split.pool(s)) for s in SPLITS},
        "sensor_presets": [p.name for p in config.presets()],
        "label_model": {
            "scorer": "service.scoring.suction.score_suction",
            "surface": "per-contact ray-cast samples of the true meshes",
            "approach": "-true normal",
            "gravity_base": list(GRAVITY_BASE),
            "com": "object's true centre of mass, unit mass",
            "support_points": "not scored: quality = seal = wrench = 0",
        },
        "settling": "physics-free drop with static stability check",
    }


# Per-worker state, set by ``_init_worker`` (one generator and object cache per process).
_WORKER: SceneGenerator | None = None


def _init_worker(config: SynthConfig, split: ObjectSplit, mesh_dir: Path | None) -> None:
    global _WORKER
    _WORKER = SceneGenerator(config, split, ObjectCatalog(config.catalog_seed, mesh_dir))


def _generate(index: int) -> SceneRecord:
    assert _WORKER is not None
    return _WORKER.generate(index)


def _records(indices: list[int], config, split, mesh_dir, workers: int) -> Iterator[SceneRecord]:
    if workers <= 1:
        _init_worker(config, split, mesh_dir)
        for i in indices:
            yield _generate(i)
        return
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(workers, initializer=_init_worker, initargs=(config, split, mesh_dir)) as pool:
        yield from pool.imap(_generate, indices, chunksize=1)


def prepare_split(out: Path, mesh_dir: Path | None, catalog_seed: int,
                  split_seed: int | None = None) -> ObjectSplit:
    """The object split of the dataset in ``out``: read split.json if present (so every
    part of a sharded run uses the same one), else build and write it."""
    path = out / "split.json"
    if path.is_file():
        return ObjectSplit.from_json(json.loads(path.read_text()))
    kwargs = {} if split_seed is None else {"split_seed": split_seed}
    split = build_object_split(available_real_meshes(mesh_dir), catalog_seed=catalog_seed,
                               **kwargs)
    out.mkdir(parents=True, exist_ok=True)
    split.write(out)
    return split


def run_synth(
    config: SynthConfig,
    out: Path,
    mesh_dir: Path | None,
    shard: tuple[int, int] = (0, 1),
    workers: int = 1,
    preview: bool = False,
    progress: bool = True,
) -> dict:
    """Generate this process's shards into ``out`` and (re)write the card from every
    sidecar present. Returns the card."""
    out = Path(out)
    split = prepare_split(out, mesh_dir, config.catalog_seed)
    settings = settings_of(config, split)
    revision = code_revision()
    units = [
        u for u in select_units(plan_units(config.num_scenes, config.scenes_per_shard), *shard)
        if not ((out / f"{u.stem}.npz").is_file() and (out / f"{u.stem}.json").is_file())
    ]
    for s in SPLITS:
        (out / s).mkdir(parents=True, exist_ok=True)
    indices = [i for u in units for i in u.scene_indices]
    previews = 0
    bar = tqdm(total=len(indices), desc="synth", unit="scene", disable=not progress)
    stream = _records(indices, config, split, mesh_dir, workers)
    for unit in units:
        records = []
        for _ in unit.scene_indices:
            record = next(stream)
            records.append(record)
            bar.update(1)
            if preview and previews < PREVIEW_SCENES:
                write_preview(record, out / "preview" / f"{record.scene_id}.png",
                              config.positive_threshold)
                previews += 1
        write_shard(out / f"{unit.stem}.npz", records)
        summary = shard_summary(records, settings, unit.split, unit.shard)
        summary["code_revision"] = revision
        (out / f"{unit.stem}.json").write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    bar.close()
    stream.close()
    return build_card(out)
