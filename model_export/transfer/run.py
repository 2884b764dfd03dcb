"""``run_transfer``: the whole transfer evaluation of one model bundle, written as
``transfer.json`` (settings, held-out objects, sensor constants, rows and every
per-scene record), ``transfer-summary.json`` (the same without the records) and
``transfer.md`` (the tables)."""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from model_export.objects.catalog import DEFAULT_CATALOG_SEED, ObjectCatalog
from model_export.objects.meshes import DEFAULT_MESH_DIR
from model_export.render.sensor import (
    STRUCTURED_LIGHT,
    TRAINING_RANGES_COMMON,
    TRAINING_RANGES_STEREO,
    TRAINING_RANGES_TOF,
)
from model_export.scenes.cameras import SECOND_SENSOR_PRESET, SENSOR_PRESETS
from model_export.transfer import report as rp
from model_export.transfer.defaults import DEFAULT_SEED
from model_export.transfer.heldout import held_out_real_meshes, model_split_seed
from model_export.transfer.real_frames import DEFAULT_DEPTH_DIR, frame_records, load_real_frames
from model_export.transfer.serving import TOP_K, serving_predictors
from model_export.transfer.synthetic import (
    CLUTTER_OBJECTS,
    SENSORS,
    evaluation_scene,
    scene_records,
)

logger = logging.getLogger(__name__)

POLICIES = ("learned", "analytic")
#: Log progress every this many scenes.
LOG_EVERY = 10
SUMMARY_FILE = "transfer-summary.json"
RECORD_KEYS = ("synthetic_records", "real_records")


@dataclass(frozen=True)
class TransferConfig:
    """What one transfer run evaluates (recorded in ``transfer.json``)."""

    model_dir: Path
    policies: tuple[str, ...] = POLICIES
    sensors: tuple[str, ...] = ("second",)
    scenes_single: int = 60
    scenes_clutter: int = 30
    real_frames: Path | None = DEFAULT_DEPTH_DIR
    mesh_dir: Path = DEFAULT_MESH_DIR
    seed: int = DEFAULT_SEED
    #: Segmentation figures of ``service.scene`` (skipped where it is not importable).
    segmentation: bool = True
    #: Scenes drawn in the segmentation picture.
    pictures: int = 4
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        unknown = set(self.sensors) - set(SENSORS)
        if unknown:
            raise ValueError(f"unknown sensors {sorted(unknown)} (known: {SENSORS})")


def sensor_description() -> dict:
    return {
        "second": {"preset": asdict(SECOND_SENSOR_PRESET), "model": STRUCTURED_LIGHT},
        "training": {"presets": [asdict(p) for p in SENSOR_PRESETS],
                     "ranges": {"all": TRAINING_RANGES_COMMON, "stereo": TRAINING_RANGES_STEREO,
                                "tof": TRAINING_RANGES_TOF}},
    }


def run_transfer(cfg: TransferConfig, out_dir: Path) -> dict:
    """Evaluate ``cfg.model_dir`` (see the package doc); returns the report."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    predictors = serving_predictors(cfg.model_dir, cfg.policies)
    split_seed = model_split_seed(cfg.model_dir)
    held_out = held_out_real_meshes(cfg.mesh_dir, split_seed)
    if not held_out and (cfg.scenes_single or cfg.scenes_clutter):
        raise RuntimeError(f"no held-out real mesh under {cfg.mesh_dir}")
    logger.info("held-out real meshes (split seed %d): %s", split_seed, ", ".join(held_out))
    catalog = ObjectCatalog(DEFAULT_CATALOG_SEED, cfg.mesh_dir)
    segmenter = None
    if cfg.segmentation:
        from model_export.transfer import segmentation

        segmenter = segmentation.Segmentation.create(predictors, cfg.pictures)
    records: list[dict] = []
    start = time.perf_counter()
    done = 0
    for sensor in cfg.sensors:
        for kind, count in (("single", cfg.scenes_single), ("clutter", cfg.scenes_clutter)):
            for i in range(count):
                item = evaluation_scene(i, kind, sensor, held_out, catalog, cfg.seed)
                records.extend(scene_records(item, predictors, sensor))
                if segmenter is not None:
                    segmenter.add(item, sensor)
                done += 1
                if done % LOG_EVERY == 0:
                    logger.info("%d scenes in %.0f s", done, time.perf_counter() - start)
    frames = load_real_frames(cfg.real_frames) if cfg.real_frames is not None else []
    real: list[dict] = []
    for frame in frames:
        real.extend(frame_records(frame, predictors))
    report: dict[str, Any] = {
        "model_dir": str(cfg.model_dir),
        "models": {p: vars(pr.policies[p].identity) for p, pr in predictors.items()},
        "policies": list(cfg.policies),
        "sensors": list(cfg.sensors),
        "seed": cfg.seed,
        "top_k": TOP_K,
        "clutter_objects": list(CLUTTER_OBJECTS),
        "split_seed": split_seed,
        "held_out_objects": list(held_out),
        "sensor_models": sensor_description(),
        "synthetic_rows": rp.synthetic_rows(records),
        "per_object_rows": rp.per_object_rows(records),
        "breakdown_rows": rp.breakdown_rows(records),
        "real_rows": rp.real_rows(real),
        "real_frames": [{"frame": f.name, "extrinsics": f.extrinsics,
                         "mask_source": f.mask_source} for f in frames],
        "wall_time_s": time.perf_counter() - start,
        "synthetic_records": records,
        "real_records": real,
    }
    if segmenter is not None:
        report.update(segmenter.finish(out_dir))
    (out_dir / "transfer.json").write_text(json.dumps(report, indent=1, default=str) + "\n")
    (out_dir / SUMMARY_FILE).write_text(json.dumps(summary(report), indent=1, default=str) + "\n")
    (out_dir / "transfer.md").write_text(markdown(report))
    return report


def summary(report: dict) -> dict:
    """The report without its per-scene and per-frame records (a baseline to compare
    a later run with: ``report.comparison_table``)."""
    return {k: v for k, v in report.items() if k not in RECORD_KEYS}


def markdown(report: dict) -> str:
    md = ["# Transfer evaluation", "",
          f"Model `{report['model_dir']}`; held-out real meshes (split seed "
          f"{report['split_seed']}): {', '.join(report['held_out_objects'])}; top-"
          f"{report['top_k']} asked with no mask and no workspace; seed {report['seed']}.", ""]
    if report["synthetic_rows"]:
        md += ["## Synthetic scenes of held-out meshes, judged on the true meshes", "",
               rp.synthetic_table(report["synthetic_rows"]), "",
               "### Single objects, top-1 per object", "",
               rp.object_table(report["per_object_rows"]), ""]
        if report.get("breakdown_rows"):
            md += ["### Where the failures are: by the answer's confidence and by how "
                   "much of the object the sensor read", "",
                   rp.breakdown_table(report["breakdown_rows"]), ""]
    if report["real_rows"]:
        md += ["## Real frames", "", rp.real_table(report["real_rows"]), "",
               rp.real_frame_table(report["real_records"]), ""]
    if report.get("segmentation_rows"):
        from model_export.transfer.segmentation import segmentation_table

        md += ["## Scene model segmentation against the true instances", "",
               segmentation_table(report["segmentation_rows"]), ""]
        if report.get("segmentation_picture"):
            md += [f"![segmentation]({report['segmentation_picture']})", ""]
    return "\n".join(md)
