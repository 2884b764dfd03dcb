"""Scenes: objects rest on the support and on each other without interpenetrating."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from model_export.dataset.splits import build_object_split
from model_export.objects.catalog import ObjectCatalog
from model_export.scenes.cameras import (
    CAMERA_DISTANCE_RANGE_M,
    CAMERA_ELEVATION_RANGE_DEG,
    random_camera_pose,
)
from model_export.scenes.scene import DROP_SAMPLE_SPACING_M, make_scene, sample_surface

#: Allowed penetration depth: the contact search works on samples this far apart.
PENETRATION_TOL_M = DROP_SAMPLE_SPACING_M
SCENES = 4
#: A resting object is this close to what holds it (surface samples 2 mm apart).
CONTACT_TOL_M = 0.002


def _distance(vertices, faces, points) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(vertices.astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(faces.astype(np.int32))
    scene.add_triangles(mesh)
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def _occupancy(vertices, faces, points) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(vertices.astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(faces.astype(np.int32))
    scene.add_triangles(mesh)
    q = o3d.core.Tensor(points.astype(np.float32))
    inside = scene.compute_occupancy(q).numpy() > 0.5
    depth = scene.compute_distance(q).numpy()
    return inside & (depth > PENETRATION_TOL_M)


@pytest.fixture(scope="module")
def catalog_and_pool():
    catalog = ObjectCatalog()
    split = build_object_split((), catalog_seed=catalog.catalog_seed)
    # Watertight single-part families only: occupancy needs a closed mesh.
    closed = {"box", "cylinder", "ellipsoid", "capsule", "bottle", "convex_hull",
              "bevelled_box", "dented_box"}
    pool = [o for o in split.pool("train") if split.families[o] in closed]
    return catalog, pool


@pytest.mark.slow
def test_clutter_objects_do_not_interpenetrate(catalog_and_pool):
    catalog, pool = catalog_and_pool
    for k in range(SCENES):
        rng = np.random.default_rng([5, k])
        scene = make_scene(f"s{k}", "clutter", pool, catalog, rng)
        assert 1 <= len(scene.objects) <= 8
        for i, a in enumerate(scene.objects):
            pts = sample_surface(a.vertices_base_m, a.asset.faces, 0.003, 4000, rng)
            assert pts[:, 2].min() >= scene.support_top_z_m - PENETRATION_TOL_M
            for j, b in enumerate(scene.objects):
                if i != j:
                    bad = _occupancy(b.vertices_base_m, b.asset.faces, pts)
                    assert not bad.any(), (k, a.asset.object_id, b.asset.object_id)


def test_every_dropped_object_touches_the_table_or_another_object(catalog_and_pool):
    """Settling stops at the first contact: nothing floats."""
    catalog, pool = catalog_and_pool
    scene = make_scene("s", "clutter", pool, catalog, np.random.default_rng(3))
    assert len(scene.objects) >= 2
    rng = np.random.default_rng(0)
    for obj in scene.objects:
        pts = sample_surface(obj.vertices_base_m, obj.asset.faces, 0.002, 20000, rng)
        gap = pts[:, 2].min() - scene.support_top_z_m
        for other in scene.objects:
            if other is not obj:
                d = _distance(other.vertices_base_m, other.asset.faces, pts)
                gap = min(gap, float(d.min()))
        assert gap < CONTACT_TOL_M, obj.asset.object_id


def test_single_scene_rests_on_the_table_in_a_stable_pose(catalog_and_pool):
    catalog, pool = catalog_and_pool
    scene = make_scene("s", "single", pool, catalog, np.random.default_rng(1))
    assert len(scene.objects) == 1
    assert abs(scene.objects[0].vertices_base_m[:, 2].min() - scene.support_top_z_m) < 1e-6


def test_camera_distance_and_elevation_within_range():
    target = np.array([0.5, 0.0, 0.0])
    for k in range(50):
        T = random_camera_pose(target, np.random.default_rng(k))
        R = T[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        assert np.isclose(np.linalg.det(R), 1.0)
        offset = T[:3, 3] - target
        # The look-at point is jittered by a few cm; allow that much.
        dist = np.linalg.norm(offset)
        assert CAMERA_DISTANCE_RANGE_M[0] - 0.15 < dist < CAMERA_DISTANCE_RANGE_M[1] + 0.15
        # The optical axis points down at 40-90 deg elevation.
        down = -R[:, 2][2]
        elevation = np.rad2deg(np.arcsin(np.clip(down, -1, 1)))
        assert CAMERA_ELEVATION_RANGE_DEG[0] - 1e-6 <= elevation <= 90.0


@pytest.mark.realdata
def test_bin_scene_with_real_meshes_renders_and_labels(mesh_dir):
    from model_export.dataset.generate import SceneGenerator, SynthConfig
    from model_export.objects.meshes import available_real_meshes
    from service.geometry.preprocess import PreprocessParams

    catalog = ObjectCatalog(mesh_dir=mesh_dir)
    split = build_object_split(available_real_meshes(mesh_dir), catalog_seed=catalog.catalog_seed)
    pool = [o for o in split.pool("train") if "/" in o]
    rng = np.random.default_rng(0)
    for _ in range(20):
        scene = make_scene("b", "clutter", pool, catalog, rng)
        if scene.support == "bin":
            break
    assert scene.support == "bin" and len(scene.supports) == 2
    bin_vertices = scene.supports[1][0]
    lo, hi = bin_vertices.min(axis=0), bin_vertices.max(axis=0)
    for obj in scene.objects:
        centre = obj.com_base_m
        assert np.all(centre[:2] > lo[:2]) and np.all(centre[:2] < hi[:2])
        assert obj.vertices_base_m[:, 2].min() > scene.support_top_z_m  # on the bin floor
    cfg = SynthConfig(seed=0, num_points=256, image_width=160,
                      preprocess=PreprocessParams(num_points=256))
    record = SceneGenerator(cfg, split, catalog).generate(0)
    record.validate()
    assert all(o in split.pool("train") for o in record.object_ids)


def test_support_test_accepts_a_com_over_its_contacts_and_rejects_an_overhang():
    from model_export.scenes.scene import supported

    square = np.array([[0, 0], [0.02, 0], [0.02, 0.02], [0, 0.02]], float)
    assert supported(np.array([0.01, 0.01]), square)
    assert not supported(np.array([0.05, 0.01]), square)
    line = np.array([[0, 0], [0.01, 0], [0.02, 0]], float)  # collinear: near a point only
    assert supported(np.array([0.01, 0.001]), line)
    assert not supported(np.array([0.01, 0.02]), line)
    assert not supported(np.array([0.0, 0.0]), np.zeros((0, 2)))


def test_stacked_objects_have_their_centre_of_mass_over_what_holds_them(catalog_and_pool):
    from model_export.scenes.scene import SUPPORT_MARGIN_M

    catalog, pool = catalog_and_pool
    rng = np.random.default_rng(0)
    for k in range(3):
        scene = make_scene("s", "clutter", pool, catalog, np.random.default_rng([9, k]))
        for obj in scene.objects:
            pts = sample_surface(obj.vertices_base_m, obj.asset.faces, 0.002, 20000, rng)
            lowest = pts[:, 2].min()
            if abs(lowest - scene.support_top_z_m) < 1e-6:
                continue  # on the table in a stable pose
            # The centre of mass lies over the object's own lowest region or beyond it
            # by no more than the contact hull allows: its xy is within the footprint.
            foot = pts[pts[:, 2] < lowest + 0.01, :2]
            com = obj.com_base_m[:2]
            assert np.all(com >= foot.min(axis=0) - SUPPORT_MARGIN_M - 0.01)
            assert np.all(com <= foot.max(axis=0) + SUPPORT_MARGIN_M + 0.01)


def test_real_meshes_get_their_share_of_draws():
    from model_export.scenes.scene import REAL_MESH_SHARE, draw_objects

    pool = [f"box-{i:04d}" for i in range(300)] + ["ycb/a", "ycb/b"]
    drawn = draw_objects(pool, 4000, np.random.default_rng(0))
    share = np.mean(["/" in o for o in drawn])
    assert abs(share - REAL_MESH_SHARE) < 0.03
    assert set(drawn) <= set(pool)
    assert draw_objects(["ycb/a"], 3, np.random.default_rng(0)) == ["ycb/a"] * 3
    assert all("/" not in o for o in draw_objects(pool[:10], 50, np.random.default_rng(1)))
