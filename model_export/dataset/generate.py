"""One labelled scene from (config, scene index): scene -> render -> sensor -> the
service's preprocessing -> network input sampling -> labels on the true meshes.

All randomness of scene i comes from ``np.random.default_rng([seed, i, attempt])``, so
a scene is the same whichever process, shard or machine generates it.
"""

from __future__ import annotations

import logging
import subprocess
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from model_export.dataset.record import SceneRecord
from model_export.dataset.splits import ObjectSplit, scene_split
from model_export.labels.labeller import DEFAULT_POSITIVE_THRESHOLD, label_points
from model_export.objects.catalog import DEFAULT_CATALOG_SEED, ObjectCatalog
from model_export.render.raycast import RenderedView, render_view, stereo_shadow_mask
from model_export.render.sensor import DEPTH_UNIT_M, SensorModel, apply_sensor_model
from model_export.scenes.cameras import SENSOR_PRESETS, SensorPreset
from model_export.scenes.scene import Scene, make_scene
from service.geometry.preprocess import PreprocessParams, preprocess, sample_network_input
from service.scene import SceneParams, build_scene
from service.scene.context import CONTEXT_VERSION, object_context
from service.types import DEFAULT_CUP_RADIUS_M

logger = logging.getLogger(__name__)

#: Version of the generator; bump when the data it makes changes meaning.
GENERATOR_VERSION = "1.1.0"
#: Attempts per scene before giving up (an attempt fails when the camera sees too few
#: points of the workspace, e.g. looking past the objects, or a single small object
#: leaves fewer than ``MIN_CLOUD_POINTS`` above the support: measured, 8 attempts in a
#: row for one scene of a single-object set). Attempt k draws from (seed, index, k), so
#: a scene that succeeded within fewer attempts is the same scene.
MAX_ATTEMPTS = 32
#: An observation needs at least this many preprocessed points to become a scene.
MIN_CLOUD_POINTS = 256
#: ... and at least this many of its input points on objects.
MIN_OBJECT_POINTS = 32


@dataclass(frozen=True)
class SynthConfig:
    """Everything that defines a dataset's content (recorded in its card)."""

    seed: int = 0
    num_scenes: int = 100
    kind: str = "mixed"
    num_points: int = 2048
    cup_radius_m: float = DEFAULT_CUP_RADIUS_M
    positive_threshold: float = DEFAULT_POSITIVE_THRESHOLD
    preprocess: PreprocessParams = field(default_factory=PreprocessParams)
    catalog_seed: int = DEFAULT_CATALOG_SEED
    scenes_per_shard: int = 64
    #: Image width to scale every sensor preset to (None = native); for fast tests.
    image_width: int | None = None
    #: Store each input point's object context (``service.scene.context``, from the
    #: service's scene model of the same frame) as the records' ``context``.
    context: bool = True

    def presets(self) -> tuple[SensorPreset, ...]:
        if self.image_width is None:
            return SENSOR_PRESETS
        return tuple(
            p.scaled(self.image_width, round(p.height * self.image_width / p.width))
            for p in SENSOR_PRESETS
        )

    def to_dict(self) -> dict:
        out = asdict(self)
        out["preprocess"] = self.preprocess.to_dict()
        return out


def code_revision() -> str | None:
    """``git rev-parse HEAD`` of the repository this package lives in, if available."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
            capture_output=True, text=True, timeout=10, check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def scene_id(seed: int, index: int) -> str:
    return f"{seed}-{index:07d}"


def observe(scene: Scene, rng: np.random.Generator) -> tuple[RenderedView, SensorModel, np.ndarray]:
    """What the scene's camera reports: the noiseless render, the sensor model drawn for
    the scene's preset, and the sensor's depth image (H, W) uint16 millimetres."""
    view = render_view(scene.raycaster(), scene.intrinsics, scene.T_base_cam)
    sensor = SensorModel.sample(scene.preset, scene.intrinsics.fx, rng)
    shadow = None
    if sensor.stereo_shadows:
        shadow = stereo_shadow_mask(
            scene.raycaster(), view, scene.T_base_cam, scene.preset.baseline_m
        )
    depth_mm = apply_sensor_model(
        view.depth_m, view.cos_incidence, sensor, rng, shadow,
        instance_map=scene.instance_of_geometry(view.geometry),
    )
    return view, sensor, depth_mm


class SceneGenerator:
    """Generates labelled scenes; holds the per-process object cache."""

    def __init__(self, config: SynthConfig, split: ObjectSplit, catalog: ObjectCatalog):
        self.config = config
        self.split = split
        self.catalog = catalog

    def generate(self, index: int) -> SceneRecord:
        """The labelled scene of global index ``index`` (see module doc)."""
        cfg = self.config
        split_name, _ = scene_split(index)
        pool = self.split.pool(split_name)
        last_error = "no attempt"
        for attempt in range(MAX_ATTEMPTS):
            rng = np.random.default_rng([cfg.seed, index, attempt])
            try:
                record, last_error = self._attempt(index, attempt, split_name, pool, rng)
            except (RuntimeError, ValueError) as exc:
                # A scene that cannot be built (nothing placeable, a degenerate view) is
                # one more rejected attempt, not the end of a long run.
                record, last_error = None, f"{type(exc).__name__}: {exc}"
                logger.warning("scene %d attempt %d failed: %s", index, attempt, last_error)
            if record is not None:
                return record
            logger.debug("scene %d attempt %d rejected: %s", index, attempt, last_error)
        raise RuntimeError(
            f"scene {index}: no usable view in {MAX_ATTEMPTS} attempts ({last_error})"
        )

    def _attempt(self, index, attempt, split_name, pool, rng):
        cfg = self.config
        sid = scene_id(cfg.seed, index)
        scene = make_scene(sid, cfg.kind, pool, self.catalog, rng, presets=cfg.presets())
        view, sensor, depth_mm = observe(scene, rng)
        depth_m = depth_mm.astype(np.float32) * np.float32(DEPTH_UNIT_M)
        cloud = preprocess(
            depth_m, scene.intrinsics, scene.T_base_cam, cfg.preprocess,
            workspace=scene.workspace_base_m,
        )
        if len(cloud) < min(MIN_CLOUD_POINTS, cfg.num_points):
            return None, f"{len(cloud)} points after preprocessing"
        idx = sample_network_input(cloud, cfg.num_points, rng)
        labels = label_points(
            scene, view, cloud.points_base_m[idx], cloud.pixels_uv[idx], cfg.cup_radius_m
        )
        if int(np.sum(labels.instance_ids >= 0)) < MIN_OBJECT_POINTS:
            return None, "too few points on objects"
        context = None
        scene_instances = None
        if cfg.context:
            # The service's scene model of the same frame and cloud, as serving builds it.
            model = build_scene(cloud, SceneParams())
            context = object_context(cloud.points_cam_m, idx, model,
                                     np.asarray(cloud.T_base_cam, np.float64)[:3, :3])
            scene_instances = len(model.instances)
        meta = {
            "split": split_name,
            "index": int(index),
            "attempt": int(attempt),
            "kind": scene.kind,
            "support": scene.support,
            "sensor_preset": scene.preset.name,
            "sensor": sensor.to_dict(),
            "families": [o.asset.family for o in scene.objects],
            "com_base_m": [o.com_base_m.tolist() for o in scene.objects],
            "T_base_obj": [o.T_base_obj.tolist() for o in scene.objects],
            "workspace_base_m": [b.tolist() for b in scene.workspace_base_m],
            "support_top_z_m": scene.support_top_z_m,
            "cloud_points": len(cloud),
        }
        if context is not None:
            meta["context_version"] = CONTEXT_VERSION
            meta["scene_model_instances"] = scene_instances
        record = SceneRecord(
            depth_mm=depth_mm,
            K=scene.intrinsics.K,
            T_base_cam=np.asarray(cloud.T_base_cam, np.float64),
            points_base_m=np.ascontiguousarray(cloud.points_base_m[idx], np.float32),
            normals_base=np.ascontiguousarray(cloud.normals_base[idx], np.float32),
            pixels_uv=np.ascontiguousarray(cloud.pixels_uv[idx], np.float32),
            quality=labels.quality,
            seal=labels.seal,
            wrench=labels.wrench,
            collision=labels.collision,
            true_normals_base=labels.true_normals_base,
            instance_ids=labels.instance_ids,
            object_ids=[o.asset.object_id for o in scene.objects],
            scene_id=sid,
            meta=meta,
            context=context,
        )
        return record, ""
