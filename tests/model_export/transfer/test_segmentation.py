"""Segmentation figures of the scene model (``service.scene``) on a rendered scene."""

from __future__ import annotations

import numpy as np
import pytest

from model_export.dataset.generate import observe
from model_export.render.sensor import DEPTH_UNIT_M
from model_export.scenes.cameras import SENSOR_PRESETS, look_at_camera
from model_export.scenes.scene import compose_scene
from model_export.transfer.segmentation import PICTURE_FILE, Segmentation
from model_export.transfer.synthetic import EvalScene
from service.geometry.preprocess import PreprocessParams

from ..data.conftest import SCENE_XY, box_asset, pose_at

scene_model = pytest.importorskip("service.scene", reason="the scene model is not in this tree")


def _two_boxes() -> EvalScene:
    preset = SENSOR_PRESETS[3]
    camera = look_at_camera(np.array([*SCENE_XY, 0.7]), np.array([*SCENE_XY, 0.0]), 0.0)
    scene = compose_scene(
        [(box_asset((0.08, 0.06, 0.05)), pose_at(0.025, xy=SCENE_XY - [0.07, 0.0])),
         (box_asset((0.06, 0.06, 0.08)), pose_at(0.04, xy=SCENE_XY + [0.07, 0.0]))],
        preset.intrinsics(), camera, preset=preset)
    view, model, depth_mm = observe(scene, np.random.default_rng(0))
    depth_m = np.where(depth_mm > 0, depth_mm * DEPTH_UNIT_M, np.nan).astype(np.float32)
    on_objects = scene.instance_of_geometry(view.geometry) >= 0
    return EvalScene(scene, view, model, depth_m,
                     float(((depth_mm > 0) & on_objects).sum() / on_objects.sum()))


def test_two_separate_boxes_are_found_as_two_instances(tmp_path):
    seg = Segmentation(scene_model.build_scene, PreprocessParams(pixel_stride=2), pictures=2)
    seg.add(_two_boxes(), "training")
    rows = {r["kind"]: r for r in seg.rows()}
    assert rows["all"]["true_instances"] == 2
    assert rows["all"]["recall"] == 1.0 and rows["all"]["mean_matched_iou"] > 0.7
    assert seg.finish(tmp_path)["segmentation_picture"] == PICTURE_FILE
    assert (tmp_path / PICTURE_FILE).stat().st_size > 0
