"""The sensor model does what docs/DATASET.md claims, statistically."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from model_export.render.raycast import render_view, stereo_shadow_mask
from model_export.render.sensor import (
    DEPTH_UNIT_M,
    SensorModel,
    apply_sensor_model,
    correlated_unit_noise,
    hole_mask,
)

from .conftest import box_asset, overhead_scene, pose_at

SHAPE = (240, 320)
#: Only the axial noise and quantisation: everything else off.
NOISE_ONLY = SensorModel(
    flying_pixel_probability=0.0, hole_fraction=0.0, grazing_start_deg=89.0,
    grazing_full_deg=90.0, stereo_shadows=False,
)
QUANT_VAR_M2 = DEPTH_UNIT_M**2 / 12.0


def _plane(depth_m: float) -> tuple[np.ndarray, np.ndarray]:
    return np.full(SHAPE, depth_m), np.ones(SHAPE)


@pytest.mark.parametrize("depth_m", [0.5, 1.0, 1.5])
@pytest.mark.parametrize("kind", ["stereo", "tof"])
def test_axial_noise_has_the_claimed_mean_and_std(depth_m, kind):
    model = replace(NOISE_ONLY, kind=kind)
    depth, cos = _plane(depth_m)
    out = apply_sensor_model(depth, cos, model, np.random.default_rng(1)).astype(float) * 1e-3
    error = out - depth_m
    sigma = float(model.sigma_z_m(depth_m))
    expected_std = np.sqrt(sigma**2 + QUANT_VAR_M2)
    # Correlated noise has fewer independent samples: a loose but meaningful tolerance.
    assert abs(error.std() - expected_std) < 0.05 * expected_std
    assert abs(error.mean()) < 0.1 * expected_std + 1e-4


def test_stereo_noise_grows_with_depth_squared():
    model = NOISE_ONLY
    assert model.sigma_z_m(1.0) == pytest.approx(4 * model.sigma_z_m(0.5))
    assert model.sigma_z_m(1.0) == pytest.approx(
        model.disparity_noise_px / (model.focal_px * model.baseline_m)
    )


@pytest.mark.parametrize("correlation,width", [(0.0, 1.0), (0.5, 1.5), (0.8, 2.5)])
def test_correlated_noise_keeps_unit_variance(correlation, width):
    noise = correlated_unit_noise(SHAPE, correlation, width, np.random.default_rng(2))
    assert abs(noise.std() - 1.0) < 0.03
    if correlation > 0:
        # Neighbouring pixels correlate: the smooth part shows at lag 1.
        lag = np.corrcoef(noise[:, :-1].ravel(), noise[:, 1:].ravel())[0, 1]
        assert lag > 0.5 * correlation


def test_holes_cover_the_claimed_fraction_in_blobs():
    mask = hole_mask(SHAPE, 0.02, 4.0, np.random.default_rng(3))
    assert abs(mask.mean() - 0.02) < 1e-3
    # Blobs, not salt: most hole pixels have a hole neighbour.
    neighbour = np.zeros_like(mask)
    neighbour[:, 1:] |= mask[:, :-1]
    neighbour[:, :-1] |= mask[:, 1:]
    assert (mask & neighbour).sum() > 0.8 * mask.sum()


def test_grazing_dropout_follows_its_ramp():
    model = replace(NOISE_ONLY, grazing_start_deg=70.0, grazing_full_deg=86.0)
    rng = np.random.default_rng(4)
    drops = []
    for angle in (60.0, 78.0, 88.0):
        depth = np.full(SHAPE, 0.8)
        cos = np.full(SHAPE, np.cos(np.deg2rad(angle)))
        drops.append(float((apply_sensor_model(depth, cos, model, rng) == 0).mean()))
    assert drops[0] == 0.0
    assert abs(drops[1] - 0.5) < 0.02
    assert drops[2] == 1.0


def test_flying_pixels_only_at_discontinuities_and_between_the_depths():
    model = replace(NOISE_ONLY, disparity_noise_px=1e-6, flying_pixel_probability=1.0)
    depth = np.full(SHAPE, 1.0)
    depth[:, : SHAPE[1] // 2] = 0.7
    out = apply_sensor_model(depth, np.ones(SHAPE), model, np.random.default_rng(5)) * 1e-3
    changed = np.abs(out - depth) > 1.5e-3
    cols = np.flatnonzero(changed.any(axis=0))
    assert set(cols) <= {SHAPE[1] // 2 - 1, SHAPE[1] // 2}
    assert changed.sum() > 0.8 * 2 * SHAPE[0]
    assert np.all((out[changed] >= 0.7 - 1e-3) & (out[changed] <= 1.0 + 1e-3))


def test_output_is_millimetres_with_range_limits():
    model = NOISE_ONLY
    depth = np.full(SHAPE, np.nan)
    depth[0, :10] = 0.1  # closer than min_depth_m
    depth[1, :10] = 0.5
    out = apply_sensor_model(depth, np.ones(SHAPE), replace(model, disparity_noise_px=1e-6),
                             np.random.default_rng(6))
    assert out.dtype == np.uint16
    assert np.all(out[0, :10] == 0) and np.all(out[1, :10] == 500)
    assert np.all(out[2:] == 0)


def test_stereo_shadow_falls_beside_an_object_opposite_the_baseline():
    """The right imager sits at +x (camera frame), so a tall box hides from it the table
    just beyond its left wall: the invalid band is on the -u side of the box in the
    (left) depth image, as on a RealSense, and never on the box's top."""
    scene = overhead_scene([(box_asset((0.06, 0.06, 0.15)), pose_at(0.075))], height_m=0.4)
    view = render_view(scene.raycaster(), scene.intrinsics, scene.T_base_cam)
    shadow = stereo_shadow_mask(scene.raycaster(), view, scene.T_base_cam, 0.05)
    on_box = view.geometry == 0
    assert not np.any(shadow & on_box)
    box_cols = np.flatnonzero(on_box.any(axis=0))
    shadow_cols = np.flatnonzero(shadow.any(axis=0))
    assert len(shadow_cols) >= 3
    assert np.all(shadow_cols < box_cols.min())
    no_baseline = stereo_shadow_mask(scene.raycaster(), view, scene.T_base_cam, 0.0)
    assert not no_baseline.any()


def test_hard_material_objects_lose_the_claimed_share_of_pixels():
    from model_export.render.sensor import material_dropout_mask

    instance = np.full(SHAPE, -1)
    instance[50:150, 50:150] = 0
    instance[50:150, 200:300] = 1
    model = replace(NOISE_ONLY, material_dropout_probability=1.0,
                    material_dropout_fraction=(0.4, 0.4))
    mask = material_dropout_mask(instance, model, np.random.default_rng(7))
    assert not mask[instance < 0].any()
    for i in (0, 1):
        assert abs(mask[instance == i].mean() - 0.4) < 1e-3
    never = replace(model, material_dropout_probability=0.0)
    assert not material_dropout_mask(instance, never, np.random.default_rng(7)).any()


def test_sampled_sensors_stay_in_the_documented_ranges():
    from model_export.scenes.cameras import SENSOR_PRESETS

    rng = np.random.default_rng(8)
    for preset in SENSOR_PRESETS:
        for _ in range(20):
            m = SensorModel.sample(preset, preset.fx, rng)
            assert m.kind == preset.kind and m.focal_px == preset.fx
            assert 0.0 <= m.hole_fraction <= 0.03
            assert 65.0 <= m.grazing_start_deg <= 78.0 < m.grazing_full_deg
            if m.kind == "stereo":
                assert 0.04 <= m.disparity_noise_px <= 0.12 and m.stereo_shadows
                assert m.baseline_m == preset.baseline_m
                # D4xx datasheet: under 2 % RMS error at 2 m.
                assert m.sigma_z_m(2.0) < 0.02 * 2.0
            else:
                assert not m.stereo_shadows
                assert 0.0005 <= m.tof_noise_floor_m <= 0.002
