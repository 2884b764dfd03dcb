"""Real frames: units, extrinsics and object masks as each folder's SOURCE.md says."""

from __future__ import annotations

import numpy as np
import pytest

from model_export.transfer.real_frames import load_real_frames, mask_hits
from service.geometry.camera import backproject
from service.geometry.transform import transform_points

#: "middle-bottom" of the parallel-jaw demo's bin, world frame (its bin-position.txt),
#: and the bin's footprint half-extents its SOURCE.md checks with (metres).
BIN_HALF_EXTENTS_M = (0.3, 0.2)


@pytest.fixture(scope="module")
def frames(depth_dir):
    return {f.name: f for f in load_real_frames(depth_dir)}


def test_mask_hits_reads_pixels_and_rejects_outside_or_missing():
    mask = np.zeros((4, 5), dtype=bool)
    mask[1, 3] = True
    hits = mask_hits(mask, [[3.2, 0.8], [0.0, 0.0], [7.0, 1.0], [np.nan, 1.0]])
    assert hits.tolist() == [True, False, False, False]


@pytest.mark.realdata
def test_every_source_loads_with_its_extrinsics(frames):
    assert len(frames) == 13
    extrinsics = {name: f.extrinsics for name, f in frames.items()}
    assert extrinsics["arc_suction_demo/test-image"] == "identity"
    assert sum(e == "calibrated" for e in extrinsics.values()) == 12
    for f in frames.values():
        assert f.object_mask.shape == f.depth_m.shape == (f.intrinsics.height,
                                                           f.intrinsics.width)
        assert f.object_mask.any(), f"{f.name}: empty object mask"


@pytest.mark.realdata
def test_depth_units_match_the_source_notes(frames):
    # gqcnn: table 0.72 m below an overhead camera; APC: 0.09-1.76 m after the bit
    # rotation is undone (read naively it spreads to 6.5 m); ARC: 0.13-1.30 m.
    table = np.nanmedian(frames["gqcnn_primesense/5"].depth_m)
    assert 0.65 < table < 0.8
    apc = frames["apc_shelf/0"].depth_m
    assert np.nanmin(apc) > 0.05 and np.nanmax(apc) < 1.8
    arc = frames["arc_parallel_jaw/input-0"].depth_m
    assert np.nanmin(arc) > 0.1 and np.nanmax(arc) < 1.35


@pytest.mark.realdata
def test_calibrated_overhead_frame_puts_the_table_level_and_the_object_on_it(frames):
    f = frames["gqcnn_primesense/5"]
    points, pixels = backproject(f.depth_m, f.intrinsics)
    base = transform_points(f.T_base_cam, points)
    on_object = f.object_mask[pixels[:, 1].astype(int), pixels[:, 0].astype(int)]
    table_z = np.median(base[~on_object, 2])
    assert np.percentile(base[on_object, 2], 90) > table_z + 0.01


@pytest.mark.realdata
@pytest.mark.parametrize("camera", [0, 1])
def test_background_difference_masks_lie_in_the_bin(frames, depth_dir, camera):
    """Checked with what the mask did not use: the calibrated pose and the bin position."""
    f = frames[f"arc_parallel_jaw/input-{camera}"]
    assert f.mask_source == "background difference"
    assert 0.002 < f.object_mask.mean() < 0.2
    bin_xy = np.loadtxt(depth_dir / "arc_robot_vision" / "parallel_jaw_demo"
                        / "bin-position.txt")[:2]
    points, _ = backproject(f.depth_m, f.intrinsics, mask=f.object_mask)
    xy = transform_points(f.T_base_cam, points)[:, :2]
    inside = np.all(np.abs(xy - bin_xy) <= BIN_HALF_EXTENTS_M, axis=1)
    assert inside.mean() > 0.9


@pytest.mark.realdata
def test_suction_demo_mask_covers_the_cluttered_tote_not_the_whole_image(frames):
    f = frames["arc_suction_demo/test-image"]
    assert 0.1 < f.object_mask.mean() < 0.5
    # The tote sits in the middle of the image; its neighbours at the sides are not in it.
    cols = np.nonzero(f.object_mask.any(axis=0))[0]
    width = f.intrinsics.width
    assert cols.min() > 0.15 * width and cols.max() < 0.85 * width


@pytest.fixture(scope="module")
def served():
    from model_export.transfer.serving import serving_predictors
    from service.models import bundled_model_dir

    return serving_predictors(bundled_model_dir(), ("learned", "analytic"))


@pytest.mark.realdata
@pytest.mark.parametrize("name", ["apc_shelf/0", "apc_shelf/3", "apc_shelf/9"])
@pytest.mark.parametrize("policy", ["learned", "analytic"])
def test_a_shelf_bins_dividers_are_walls_not_objects(frames, served, name, policy):
    """The camera looks into a shelf bin whose next bin's floor, level with this one's,
    shows past the dividers' front edges: the dividers are walls, so every top-5 grasp
    lands on a masked object (once the learned top-1 on `apc_shelf/9` was on the left
    divider, and `apc_shelf/3` had grasps on the structure above the leaning item). On
    `apc_shelf/0` the sensor reads no floor at all: the walls are the steep planes with
    the scene in front of them (a learned grasp was on the left divider)."""
    from model_export.transfer.serving import ask

    f = frames[name]
    answer = ask(served[policy], policy, f.depth_m, f.intrinsics, f.T_base_cam)
    assert len(answer.scores) > 0
    assert mask_hits(f.object_mask, answer.pixels_uv).all(), answer.pixels_uv
