"""Synthetic transfer scenes: held-out real meshes, rendered by a chosen sensor, asked
of the serving pipeline and judged on the true meshes.

Scenes come from the data engine unchanged (``scenes.scene.make_scene``, then
``dataset.generate.observe``: render, sensor model), with the pool restricted to the
held-out meshes and 3-6 objects per clutter scene. Scene i of a kind draws from
``default_rng([seed, kind code, i, attempt])`` whatever the sensor, so both sensors
see the same objects in the same poses (the camera's distance follows the sensor's
working range). A view is rejected (next attempt) when fewer than
``MIN_VISIBLE_OBJECT_PIXELS`` object pixels have depth.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from model_export.dataset.generate import MAX_ATTEMPTS, observe
from model_export.labels.grasps import judge_grasps
from model_export.objects.catalog import ObjectCatalog
from model_export.render.raycast import RenderedView
from model_export.render.sensor import DEPTH_UNIT_M, SensorModel
from model_export.scenes.cameras import SECOND_SENSOR_PRESET, SENSOR_PRESETS, SensorPreset
from model_export.scenes.scene import Scene, make_scene
from model_export.transfer.defaults import DEFAULT_SEED
from model_export.transfer.serving import TOP_K, ask

logger = logging.getLogger(__name__)

#: Sensors a transfer run may render with.
SENSORS = ("second", "training")
#: Kinds of scene, and the code that separates their random streams.
KIND_CODES = {"single": 1, "clutter": 2}
#: Objects per clutter scene (inclusive).
CLUTTER_OBJECTS = (3, 6)
#: A view must show at least this many object pixels with depth.
MIN_VISIBLE_OBJECT_PIXELS = 200
#: Tries counted for "success within N tries".
FALLBACK_TRIES = 3


def sensor_presets(sensor: str) -> tuple[SensorPreset, ...]:
    if sensor == "second":
        return (SECOND_SENSOR_PRESET,)
    if sensor == "training":
        return SENSOR_PRESETS
    raise ValueError(f"sensor must be one of {SENSORS}, got {sensor!r}")


@dataclass(frozen=True)
class EvalScene:
    """A scene, its noiseless render, the sensor model drawn and its depth (metres,
    NaN = no reading); ``depth_coverage``, the share of the objects' visible pixels
    (noiseless render) that have a reading: what the sensor left of them (its
    hard-material rule takes most of some objects)."""

    scene: Scene
    view: RenderedView
    sensor: SensorModel
    depth_m: np.ndarray
    depth_coverage: float


def evaluation_scene(index: int, kind: str, sensor: str, pool: tuple[str, ...],
                     catalog: ObjectCatalog, seed: int = DEFAULT_SEED) -> EvalScene:
    """Scene ``index`` of ``kind`` from the object ids ``pool``, seen by ``sensor``."""
    last = "no attempt"
    for attempt in range(MAX_ATTEMPTS):
        rng = np.random.default_rng([seed, KIND_CODES[kind], index, attempt])
        sid = f"transfer-{kind}-{index:04d}"
        try:
            scene = make_scene(sid, kind, list(pool), catalog, rng,
                               presets=sensor_presets(sensor), clutter_objects=CLUTTER_OBJECTS)
        except RuntimeError as exc:
            last = str(exc)
            continue
        view, model, depth_mm = observe(scene, rng)
        on_objects = scene.instance_of_geometry(view.geometry) >= 0
        visible = (depth_mm > 0) & on_objects
        if int(visible.sum()) < MIN_VISIBLE_OBJECT_PIXELS:
            last = f"{int(visible.sum())} object pixels with depth"
            continue
        depth_m = np.where(depth_mm > 0, depth_mm * DEPTH_UNIT_M, np.nan).astype(np.float32)
        return EvalScene(scene, view, model, depth_m,
                         float(visible.sum() / max(int(on_objects.sum()), 1)))
    raise RuntimeError(f"{kind} scene {index}: no usable view in {MAX_ATTEMPTS} ({last})")


def scene_records(item: EvalScene, predictors: Mapping[str, Any], sensor: str
                  ) -> Iterator[dict]:
    """One record per policy: the answer's top grasps judged on the true meshes."""
    scene = item.scene
    for policy, predictor in predictors.items():
        answer = ask(predictor, policy, item.depth_m, scene.intrinsics, scene.T_base_cam)
        judged = judge_grasps(scene, answer.positions_m, answer.approaches)
        top = 0 if len(answer.scores) else None
        yield {
            "scene_id": scene.scene_id,
            "kind": scene.kind,
            "support": scene.support,
            "sensor": sensor,
            "sensor_preset": scene.preset.name,
            "objects": [o.asset.object_id for o in scene.objects],
            "policy": policy,
            "num_grasps": len(answer.scores),
            "scores": answer.scores.tolist(),
            "success": judged.success.tolist(),
            "causes": list(judged.cause),
            "seal": judged.seal.tolist(),
            "wrench": judged.wrench.tolist(),
            "instance": judged.instance.tolist(),
            "near_edge": judged.near_edge.tolist(),
            "angle_error_deg": [None if not np.isfinite(a) else float(a)
                                for a in judged.angle_error_deg],
            "top1_object": (scene.objects[judged.instance[0]].asset.object_id
                            if top is not None and judged.instance[0] >= 0 else None),
            "warnings": list(answer.warnings),
            "depth_coverage": item.depth_coverage,
            "total_ms": float(answer.timings_ms.get("total", float("nan"))),
            "top_k": TOP_K,
        }
