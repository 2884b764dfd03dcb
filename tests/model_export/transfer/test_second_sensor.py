"""The second sensor model differs from everything training samples."""

from __future__ import annotations

import numpy as np

from model_export.render.raycast import render_view, stereo_shadow_mask
from model_export.render.sensor import (
    STRUCTURED_LIGHT,
    TRAINING_RANGES_COMMON,
    TRAINING_RANGES_STEREO,
    TRAINING_RANGES_TOF,
    SensorModel,
    apply_sensor_model,
    edge_dropout_mask,
    quantise_disparity,
)
from model_export.scenes.cameras import (
    CAMERA_DISTANCE_RANGE_M,
    FOCAL_JITTER_FRACTION,
    SECOND_SENSOR_PRESET,
    SENSOR_PRESETS,
    look_at_camera,
)
from model_export.scenes.scene import compose_scene
from model_export.transfer.synthetic import sensor_presets

from ..data.conftest import SCENE_XY, box_asset, pose_at


def _fov_deg(width: int, focal: float) -> float:
    return float(np.rad2deg(2 * np.arctan(width / 2 / focal)))


def test_second_sensor_is_not_a_training_preset():
    assert SECOND_SENSOR_PRESET not in SENSOR_PRESETS
    assert SECOND_SENSOR_PRESET.kind not in {p.kind for p in SENSOR_PRESETS}
    assert sensor_presets("training") == SENSOR_PRESETS
    assert sensor_presets("second") == (SECOND_SENSOR_PRESET,)


def test_second_sensor_image_and_optics_lie_outside_the_training_presets():
    second = SECOND_SENSOR_PRESET
    sizes = {(p.width, p.height) for p in SENSOR_PRESETS}
    assert (second.width, second.height) not in sizes
    lo = min(p.fx for p in SENSOR_PRESETS) * (1 - FOCAL_JITTER_FRACTION)
    hi = max(p.fx for p in SENSOR_PRESETS) * (1 + FOCAL_JITTER_FRACTION)
    assert not lo <= second.fx * (1 - FOCAL_JITTER_FRACTION) <= hi
    assert _fov_deg(second.width, second.fx) < min(_fov_deg(p.width, p.fx)
                                                   for p in SENSOR_PRESETS)
    # The projector is on the other side of the camera from every stereo pair's imager.
    assert second.baseline_m < 0 < min(p.baseline_m for p in SENSOR_PRESETS if p.baseline_m)
    assert second.working_distance_m != CAMERA_DISTANCE_RANGE_M


def test_second_sensor_constants_lie_outside_the_training_ranges():
    ranges = {**TRAINING_RANGES_COMMON, **TRAINING_RANGES_STEREO}
    checked = 0
    for key, (lo, hi) in ranges.items():
        value = STRUCTURED_LIGHT[key]
        assert not lo <= value <= hi, f"{key} = {value} is inside training's [{lo}, {hi}]"
        checked += 1
    assert checked == len(ranges)
    tof_flying = TRAINING_RANGES_TOF["flying_pixel_probability"]
    assert not tof_flying[0] <= STRUCTURED_LIGHT["flying_pixel_probability"] <= tof_flying[1]
    defaults = SensorModel()
    for key in ("grazing_full_deg", "material_dropout_probability", "min_depth_m",
                "max_depth_m", "disparity_step_px", "edge_dropout_px"):
        assert STRUCTURED_LIGHT[key] != getattr(defaults, key), key


def test_training_sampling_never_draws_the_structured_light_effects():
    rng = np.random.default_rng(0)
    for preset in SENSOR_PRESETS:
        for _ in range(20):
            model = SensorModel.sample(preset, preset.fx, rng)
            assert model.kind != "structured"
            assert model.disparity_step_px == 0 and model.edge_dropout_px == 0
    second = SensorModel.sample(SECOND_SENSOR_PRESET, SECOND_SENSOR_PRESET.fx, rng)
    assert second.kind == "structured" and second.disparity_step_px > 0


def test_quantised_disparity_gives_depth_steps_growing_with_distance_squared():
    model = SensorModel.structured_light(SECOND_SENSOR_PRESET, SECOND_SENSOR_PRESET.fx)
    fb = model.focal_px * abs(model.baseline_m)
    for z in (0.6, 1.0):
        depth = quantise_disparity(np.linspace(z - 0.01, z + 0.01, 2001), model)
        levels = np.unique(np.round(depth, 7))
        expected = z * z * model.disparity_step_px / fb
        np.testing.assert_allclose(np.median(np.diff(levels)), expected, rtol=0.05)


def test_edges_lose_their_depth_and_shadows_fall_on_the_other_side():
    preset = SECOND_SENSOR_PRESET.scaled(258, 193)
    camera = look_at_camera(np.array([*SCENE_XY, 0.8]), np.array([*SCENE_XY, 0.0]), 0.0)
    scene = compose_scene([(box_asset((0.1, 0.1, 0.1)), pose_at(0.05))], preset.intrinsics(),
                          camera, preset=preset)
    view = render_view(scene.raycaster(), scene.intrinsics, scene.T_base_cam)
    model = SensorModel.structured_light(preset, preset.fx)
    edges = edge_dropout_mask(view.depth_m.astype(np.float64), model)
    assert edges.any()
    depth_mm = apply_sensor_model(view.depth_m, view.cos_incidence, model,
                                  np.random.default_rng(0))
    assert np.all(depth_mm[edges] == 0)
    box_u = np.nonzero(scene.instance_of_geometry(view.geometry) == 0)[1]
    # A projector on the left hides the floor right of the box; a right imager, left.
    for baseline, side in ((preset.baseline_m, 1), (-preset.baseline_m, -1)):
        shadow = stereo_shadow_mask(scene.raycaster(), view, scene.T_base_cam, baseline)
        u = np.nonzero(shadow)[1]
        assert len(u) and side * (np.median(u) - np.median(box_u)) > 0
