"""The scene model: support, up, region of interest, instances and their centres of mass."""

from __future__ import annotations

import numpy as np
import pytest

from service.geometry.camera import CameraIntrinsics, backproject
from service.geometry.preprocess import preprocess
from service.geometry.synthetic import Box, Cylinder, Scene, look_at, render_depth
from service.geometry.transform import transform_points
from service.policies.analytic import ANALYTIC_PREPROCESS
from service.scene import build_scene
from service.scene.model import (
    WARN_UP_FROM_PLANE,
    SceneParams,
    _column_means,
    _reads_in_a_lattice,
    _row_sums,
    smoothed_depth,
)

INTR = CameraIntrinsics(fx=600.0, fy=600.0, cx=319.5, cy=239.5, width=640, height=480)
T_BASE_CAM = look_at(np.array([0.05, -0.30, 0.70]), np.array([0.05, 0.02, 0.0]))
BOX = Box(center_m=(0.0, 0.0, 0.05), size_m=(0.20, 0.15, 0.10))
CAN = Cylinder(center_xy_m=(0.18, 0.10), radius_m=0.04, height_m=0.12)
SCENE = Scene(boxes=(BOX,), cylinders=(CAN,))


def _scene(depth_m, T=T_BASE_CAM):
    return build_scene(preprocess(depth_m, INTR, T, ANALYTIC_PREPROCESS))


def _angle_deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b),
                                              -1, 1))))


@pytest.fixture(scope="module")
def depth():
    return render_depth(SCENE, INTR, T_BASE_CAM)


def test_scene_finds_the_table_and_one_instance_per_object(depth):
    scene = _scene(depth)
    assert scene.up_source == "extrinsics" and scene.warnings == ()
    assert scene.support is not None
    true_up_cam = T_BASE_CAM[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    assert _angle_deg(scene.support.normal, true_up_cam) < 1.0
    assert len(scene.instances) == 2
    coms = sorted((inst.com_base_m for inst in scene.instances), key=lambda c: c[0])
    # The box: its visible top and side faces extruded to the table give its centre.
    np.testing.assert_allclose(coms[0], [0.0, 0.0, 0.05], atol=0.015)
    np.testing.assert_allclose(coms[1][:2], CAN.center_xy_m, atol=0.015)
    assert abs(coms[1][2] - CAN.height_m / 2) < 0.015
    assert not any(inst.cut_by_border for inst in scene.instances)


def test_table_points_are_outside_the_region_of_interest(depth):
    cloud = preprocess(depth, INTR, T_BASE_CAM, ANALYTIC_PREPROCESS)
    scene = build_scene(cloud)
    on_table = np.abs(cloud.points_base_m[:, 2]) < 0.003
    assert on_table.sum() > 100
    assert not scene.roi[on_table].any()
    assert np.all(scene.instance_labels[on_table] == -1)
    on_box_top = np.abs(cloud.points_base_m[:, 2] - 0.10) < 0.003
    # All but the rim, where a grid cell may fall just past the edge.
    assert np.mean(scene.instance_labels[on_box_top] >= 0) > 0.9


def test_without_extrinsics_up_comes_from_the_support(depth):
    scene = _scene(depth, np.eye(4))
    assert scene.up_source == "support" and WARN_UP_FROM_PLANE in scene.warnings
    true_up_cam = T_BASE_CAM[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    assert _angle_deg(scene.up_cam, true_up_cam) < 1.0
    assert len(scene.instances) == 2


def test_extrinsics_that_disagree_with_the_support_are_reported(depth):
    # A camera_to_base tilted by 40 degrees about base x: its +z is not the table's normal.
    c, s = np.cos(np.radians(40)), np.sin(np.radians(40))
    tilt = np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])
    scene = _scene(depth, tilt @ T_BASE_CAM)
    assert any("check the extrinsics" in w for w in scene.warnings)


def test_a_thing_the_image_border_cuts_is_flagged():
    big = Box(center_m=(0.05, 0.45, 0.08), size_m=(0.5, 0.3, 0.16))  # off the top of the view
    depth = render_depth(Scene(boxes=(BOX, big)), INTR, T_BASE_CAM)
    scene = _scene(depth)
    cut = [inst for inst in scene.instances if inst.cut_by_border]
    whole = [inst for inst in scene.instances if not inst.cut_by_border]
    assert cut and whole
    assert any(np.linalg.norm(inst.com_base_m[:2] - BOX.center_m[:2]) < 0.02 for inst in whole)


def test_a_frame_with_no_support_still_gives_a_scene():
    # Looking straight at one large box face: no plane within the tilt of up to stand on.
    T = look_at(np.array([0.0, -0.6, 0.1]), np.array([0.0, 0.0, 0.1]))
    wall = Box(center_m=(0.0, 0.0, 0.5), size_m=(2.0, 0.1, 1.0))
    depth = render_depth(Scene(table_z_m=-5.0, boxes=(wall,)), INTR, T)
    scene = _scene(depth, T)
    assert scene.support is None
    assert any("no support plane" in w for w in scene.warnings)
    assert len(scene.instances) >= 1


def test_instance_at_pixels_reads_the_grid(depth):
    scene = _scene(depth)
    box = min(scene.instances, key=lambda i: np.linalg.norm(i.com_base_m[:2]))
    cloud = preprocess(depth, INTR, T_BASE_CAM, ANALYTIC_PREPROCESS)
    rows = box.rows
    assert len(rows) > 50
    np.testing.assert_array_equal(scene.instance_at_pixels(cloud.pixels_uv[rows]), box.id)


def test_holes_where_the_readings_agree_are_filled_and_edges_stay_holes() -> None:
    depth = np.full((40, 60), 0.6, dtype=np.float32)
    depth[:, 30:] = 0.5  # a 10 cm step: an edge
    depth += np.random.default_rng(0).normal(0.0, 0.0005, depth.shape).astype(np.float32)
    valid = np.ones(depth.shape, dtype=bool)
    valid[1::2, :] = False  # every other row empty, as a registered sensor leaves it
    valid[:, 29:31] = False  # and a hole along the edge
    out = smoothed_depth(np.where(valid, depth, 0.0), valid, 1, 0.008, fill_min_readings=3)
    filled = np.isfinite(out)
    assert filled[5:35, 2:27].all() and filled[5:35, 33:58].all()
    assert abs(float(np.nanmedian(out[5:35, 2:27])) - 0.6) < 0.001
    assert not filled[1::2, 29:31].any()  # the readings around it disagree by 10 cm
    kept = smoothed_depth(np.where(valid, depth, 0.0), valid, 1, 0.008)
    assert not np.isfinite(kept[~valid]).any()  # no filling unless asked


def test_sparse_readings_count_as_a_wider_sample_spacing() -> None:
    from service.scoring.suction import DepthSurface

    depth = np.full((INTR.height, INTR.width), 0.6, dtype=np.float32)
    dense = DepthSurface(depth, INTR)
    sparse_depth = depth.copy()
    sparse_depth[1::2, :] = 0.0
    sparse = DepthSurface(sparse_depth, INTR)
    centre = np.array([[0.0, 0.0, 0.6]])
    np.testing.assert_allclose(dense.reading_density(centre), 1.0)
    assert abs(float(sparse.reading_density(centre)[0]) - 0.5) < 0.05
    ratio = sparse.sample_spacing_m(centre, 0.015) / dense.sample_spacing_m(centre, 0.015)
    assert abs(float(ratio[0]) - np.sqrt(2.0)) < 0.1


def _box_mean(values: np.ndarray, radius: int) -> np.ndarray:
    """The smoothing's window means: its row sums, then its column means."""
    rows = np.empty_like(values)
    for i in range(values.shape[0]):
        _row_sums(values[i], rows[i], radius)
    out = np.empty_like(values)
    for i in range(values.shape[0]):
        _column_means(rows, i, radius, out[i])
    return out


def test_the_smoothings_window_means_are_scipys_nearest_mode_uniform_filter():
    from scipy import ndimage

    rng = np.random.default_rng(5)
    for radius in (1, 2):
        values = (rng.normal(size=(31, 47)) * 0.01).astype(np.float32)
        mask = (rng.random((31, 47)) > 0.4).astype(np.float32)
        for x in (values, mask):
            want = ndimage.uniform_filter(x, 2 * radius + 1, mode="nearest")
            got = _box_mean(x, radius)
            assert got.dtype == np.float32 and got.shape == x.shape
            assert np.allclose(got, want, rtol=0, atol=1e-7)


def _reference_box_mean(values: np.ndarray, radius: int) -> np.ndarray:
    """Window means as sums of shifted views (the array formulation of ``_box_mean``)."""
    size = 2 * radius + 1
    h, w = values.shape
    padded = np.pad(values, radius, mode="edge")
    rows = padded[:, 0:w].copy()
    for k in range(1, size):
        rows += padded[:, k:k + w]
    out = rows[0:h].copy()
    for k in range(1, size):
        out += rows[k:k + h]
    out /= size * size
    return out


def _reference_smoothed_depth(depth, ok, radius, max_step_m, fill_min_readings):
    size = 2 * radius + 1
    ref = float(np.median(depth[ok][::16])) if ok.any() else 0.0
    zc = np.where(ok, depth - ref, 0.0).astype(np.float32)
    count = _reference_box_mean(ok.astype(np.float32), radius)
    total = _reference_box_mean(zc, radius)
    square = _reference_box_mean(zc * zc, radius)
    share = np.maximum(count, 1e-6)
    mean = total / share
    var = square / share - mean * mean
    agree = var <= (max_step_m / 2) ** 2
    smooth = ok & (count > 1.0 - 1e-3) & agree
    fill = np.zeros_like(ok) if fill_min_readings is None else (
        ~ok & (count * size * size >= max(1, fill_min_readings) - 1e-3) & agree)
    return np.where(smooth | fill, mean + ref, np.where(ok, depth, np.nan)).astype(np.float32)


@pytest.mark.parametrize("radius", [1, 2])
@pytest.mark.parametrize("fill", [None, 3])
def test_the_compiled_smoothing_equals_the_array_formulation(radius, fill):
    """``smoothed_depth``'s compiled loops give the float32 values of the shifted-view
    sums, bit for bit, on a noisy stepped surface with dropouts and empty rows."""
    rng = np.random.default_rng(radius * 10 + (fill or 0))
    depth = np.full((57, 83), 0.7, dtype=np.float32)
    depth[:, 40:] = 0.64
    depth[20:30, 10:20] = 0.698
    depth += rng.normal(0.0, 0.0015, depth.shape).astype(np.float32)
    ok = rng.random(depth.shape) > 0.03
    ok[1::4, :30] = False
    got = smoothed_depth(np.where(ok, depth, 0.0), ok, radius, 0.008, fill)
    want = _reference_smoothed_depth(np.where(ok, depth, 0.0).astype(np.float32), ok, radius,
                                     0.008, fill)
    np.testing.assert_array_equal(got, want)
    assert np.any(np.isnan(got)) and np.any(got[ok] != depth[ok])


def _shiny_box_depth(keep_quarters: tuple[tuple[int, int], ...]):
    """A box seen from straight above whose top reads only in the given quarters'
    corner patches (a shiny lid: most of it reports nothing), on a well-read table."""
    T = look_at(np.array([0.0, -0.001, 0.6]), np.zeros(3))
    box = Box(center_m=(0.0, 0.0, 0.04), size_m=(0.16, 0.12, 0.08))
    depth = render_depth(Scene(boxes=(box,)), INTR, T)
    top = np.isfinite(depth) & (depth < 0.6 - 0.06)
    vv, uu = np.nonzero(top)
    u0, u1, v0, v1 = uu.min(), uu.max(), vv.min(), vv.max()
    v, u = np.mgrid[0:depth.shape[0], 0:depth.shape[1]]
    keep = np.zeros(depth.shape, dtype=bool)
    for qu, qv in keep_quarters:
        cu = u0 + (u1 - u0) * (0.15 + 0.7 * qu)
        cv = v0 + (v1 - v0) * (0.15 + 0.7 * qv)
        keep |= (np.abs(u - cu) < 14) & (np.abs(v - cv) < 14)
    return np.where(top & ~keep, np.nan, depth), T, box


def test_fragments_of_an_object_the_sensor_read_little_of_share_the_centre_of_their_holes():
    # Two corner patches of a lid, the rest of it missing: each patch alone looks like a
    # small object at the corner; with the holes they border the centre is the box's.
    depth, T, box = _shiny_box_depth(((0, 0), (1, 1)))
    scene = _scene(depth, T)
    patches = [inst for inst in scene.instances if inst.unseen]
    assert len(patches) == 2, [inst.hole_fraction for inst in scene.instances]
    for inst in patches:
        assert np.linalg.norm(inst.com_base_m[:2] - box.center_m[:2]) > 0.03
        assert inst.hole_com_cam_m is not None
        hole_base = T[:3, :3] @ inst.hole_com_cam_m + T[:3, 3]
        np.testing.assert_allclose(hole_base[:2], box.center_m[:2], atol=0.015)
        assert abs(hole_base[2] - box.center_m[2]) < 0.015


def test_a_hole_opening_onto_the_image_border_is_not_an_objects_missing_part():
    # The same patch with the missing lid joined to a strip of no readings that runs
    # off the image: nothing bounds the hole, so it says nothing about the object.
    depth, T, _ = _shiny_box_depth(((0, 0),))
    rows = np.nonzero(np.isnan(depth).any(axis=1))[0]
    depth[(rows.min() + rows.max()) // 2 - 3:(rows.min() + rows.max()) // 2 + 3, :] = np.nan
    scene = _scene(depth, T)
    patches = [inst for inst in scene.instances if inst.unseen]
    assert patches
    assert all(inst.hole_com_cam_m is None for inst in patches)
    well_read = _scene(render_depth(SCENE, INTR, T_BASE_CAM))
    assert all(not inst.unseen and inst.hole_com_cam_m is None
               for inst in well_read.instances)


def test_a_floor_ridge_with_a_few_high_cells_is_not_an_object():
    # A plateau 5 mm above the table (a bin floor that sags around it), on it a 7 mm
    # ridge with a small 8 mm stud: the ridge's top is 12 mm above the support, inside
    # the height band, but it rises 7 mm above the floor around it; the stud's few
    # cells must not make it an object. A 10 mm thin part on the same plateau stays one.
    T = look_at(np.array([0.0, -0.001, 0.6]), np.zeros(3))
    plateau = Box(center_m=(0.0, 0.0, 0.0025), size_m=(0.16, 0.16, 0.005))
    ridge = Box(center_m=(-0.03, 0.0, 0.0085), size_m=(0.05, 0.08, 0.007))
    stud = Box(center_m=(-0.03, 0.0, 0.016), size_m=(0.006, 0.006, 0.008))
    part = Box(center_m=(0.045, 0.0, 0.01), size_m=(0.04, 0.08, 0.01))
    depth = render_depth(Scene(boxes=(plateau, ridge, stud, part)), INTR, T)
    scene = _scene(depth, T)
    assert scene.support is not None and abs(scene.support.offset) < 1.0
    centres = [T[:3, :3] @ inst.com_cam_m + T[:3, 3] for inst in scene.instances]
    assert len(scene.instances) == 1, centres
    np.testing.assert_allclose(centres[0][:2], part.center_m[:2], atol=0.01)


def test_an_unread_side_seen_obliquely_does_not_pull_the_centre_toward_the_camera():
    # A tall box seen from the front and above, read only in a strip along its top's far
    # edge: the holes are its top and its front side. A hole pixel's ray is taken at
    # half the fragments' height (where along the column it meets the object is not
    # known); at their top, the side's pixels would land 5 cm toward the camera.
    T = look_at(np.array([0.0, -0.45, 0.55]), np.array([0.0, 0.0, 0.05]))
    box = Box(center_m=(0.0, 0.0, 0.07), size_m=(0.09, 0.09, 0.14))
    depth = render_depth(Scene(boxes=(box,)), INTR, T)
    table = render_depth(Scene(boxes=()), INTR, T)
    on_box = np.isfinite(depth) & (depth < table - 0.005)
    vv, uu = np.nonzero(on_box)
    v, u = np.mgrid[0:depth.shape[0], 0:depth.shape[1]]
    strip = (np.abs(v - (vv.min() + 7)) < 4) & (u > uu.min() + 6) & (u < uu.max() - 6)
    scene = _scene(np.where(on_box & ~strip, np.nan, depth), T)
    fragments = [inst for inst in scene.instances if inst.hole_com_cam_m is not None]
    assert fragments, [inst.hole_fraction for inst in scene.instances]
    for inst in fragments:
        centre = T[:3, :3] @ inst.hole_com_cam_m + T[:3, 3]
        np.testing.assert_allclose(centre, box.center_m, atol=0.015)


def _striped(depth_m: np.ndarray) -> np.ndarray:
    """``depth_m`` with every fourth or fifth pixel row unread (rows 0, 4, 9, 13, ...), as
    a sensor whose depth is registered into a larger image leaves it."""
    v = np.arange(depth_m.shape[0])
    return np.where((v % 9 == 0) | (v % 9 == 4), np.nan, 1.0)[:, None] * depth_m


def test_a_sensors_unread_pixel_rows_are_not_holes_in_the_objects():
    # A grid row in step with the unread rows holds no reading, though the box was read
    # well: the observed surface's hole filling closes the rows, so the box's outline is
    # not next to missing depth and the box is not one the sensor read little of.
    T = look_at(np.array([0.0, -0.001, 0.6]), np.zeros(3))
    box = Box(center_m=(0.0, 0.0, 0.04), size_m=(0.16, 0.12, 0.08))
    depth = _striped(render_depth(Scene(boxes=(box,)), INTR, T))
    cloud = preprocess(depth, INTR, T, ANALYTIC_PREPROCESS)
    scene = build_scene(cloud)
    assert np.isnan(depth[::scene.grid_stride]).all(axis=1).sum() >= 20
    assert len(scene.instances) == 1
    (inst,) = scene.instances
    assert inst.hole_fraction < 0.1 and not inst.unseen and inst.hole_com_cam_m is None
    np.testing.assert_allclose(T[:3, :3] @ inst.com_cam_m + T[:3, 3], box.center_m,
                               atol=0.01)
    # Taken for a camera's own dropouts, the rows would count as holes: the two grid
    # rows of nine that are unread border two of the seven that are read.
    (as_dropouts,) = build_scene(cloud, SceneParams(lattice_unread_share=1.1)).instances
    assert as_dropouts.hole_fraction > 0.25


def test_dropouts_are_not_a_lattice():
    # Scattered dropouts, as a camera's own noise leaves them, keep their holes.
    rng = np.random.default_rng(0)
    T = look_at(np.array([0.0, -0.001, 0.6]), np.zeros(3))
    depth = render_depth(Scene(boxes=(Box(center_m=(0.0, 0.0, 0.04),
                                          size_m=(0.16, 0.12, 0.08)),)), INTR, T)
    depth[rng.random(depth.shape) < 0.02] = np.nan
    cloud = preprocess(depth, INTR, T, ANALYTIC_PREPROCESS)
    assert not _reads_in_a_lattice(cloud, SceneParams().lattice_unread_share)
    assert _reads_in_a_lattice(preprocess(_striped(depth), INTR, T, ANALYTIC_PREPROCESS),
                               SceneParams().lattice_unread_share)


def _shelf_bin(floor_read: bool):
    """A shelf bin seen from the front and a little above (extrinsics known): back wall,
    two dividers, a box and a can on the floor; with ``floor_read`` False the floor has
    no reading (a shiny metal floor), so there is no support to stand things on."""
    T = look_at(np.array([0.0, -0.55, 0.22]), np.array([0.0, 0.05, 0.06]))
    walls = (Box(center_m=(0.0, 0.21, 0.15), size_m=(0.5, 0.02, 0.3)),
             Box(center_m=(-0.17, 0.0, 0.15), size_m=(0.02, 0.44, 0.3)),
             Box(center_m=(0.17, 0.0, 0.15), size_m=(0.02, 0.44, 0.3)))
    box = Box(center_m=(0.05, 0.04, 0.06), size_m=(0.08, 0.06, 0.12))
    can = Cylinder(center_xy_m=(-0.07, -0.02), radius_m=0.035, height_m=0.1)
    depth = render_depth(Scene(boxes=(*walls, box), cylinders=(can,)), INTR, T)
    if not floor_read:
        points, pixels = backproject(depth, INTR)
        floor = transform_points(T, points)[:, 2] < 0.004
        depth[pixels[floor, 1].astype(int), pixels[floor, 0].astype(int)] = 0.0
    return depth, T, box, can


@pytest.mark.parametrize("floor_read", [True, False])
def test_a_shelf_bins_walls_are_not_objects_whether_or_not_its_floor_is_read(floor_read):
    depth, T, box, can = _shelf_bin(floor_read)
    cloud = preprocess(depth, INTR, T, ANALYTIC_PREPROCESS)
    scene = build_scene(cloud)
    assert (scene.support is None) == (not floor_read)
    base = cloud.points_base_m
    on_wall = (base[:, 1] > 0.195) | (np.abs(base[:, 0]) > 0.155)
    assert on_wall.sum() > 500
    # No wall point is on an object, and each object is one instance near its centre
    # (seen from the front, the box's is estimated at its visible face, 3 cm off).
    assert np.mean(scene.instance_labels[on_wall] >= 0) < 0.01
    centres = [inst.com_base_m for inst in scene.instances if inst.num_cells >= 40]
    assert len(centres) == 2
    for truth in (np.array(box.center_m[:2]), np.array(can.center_xy_m)):
        assert min(np.linalg.norm(c[:2] - truth) for c in centres) < 0.04
