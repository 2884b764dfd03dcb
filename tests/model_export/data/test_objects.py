"""Procedural families and real meshes: sizes, determinism, centre of mass, stable poses."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from model_export.objects.asset import asset_from_parts
from model_export.objects.catalog import DEFAULT_CATALOG_SEED, ObjectCatalog
from model_export.objects.meshes import REAL_MESHES, load_mesh_asset
from model_export.objects.procedural import (
    FAMILIES,
    MAX_SIZE_M,
    MIN_SIZE_M,
    make_procedural,
    revolve_profile,
)

VARIANTS_CHECKED = 6
#: Tolerance on sizes: boxes are clipped to 2 cm but thin plates may be thinner.
SIZE_TOL_M = 1e-6


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_family_objects_are_2_to_30_cm_and_deterministic(family):
    for i in range(VARIANTS_CHECKED):
        a = make_procedural(family, i, DEFAULT_CATALOG_SEED)
        b = make_procedural(family, i, DEFAULT_CATALOG_SEED)
        np.testing.assert_array_equal(a.vertices_m, b.vertices_m)
        longest = a.extents_m.max()
        assert MIN_SIZE_M - SIZE_TOL_M <= longest <= MAX_SIZE_M + SIZE_TOL_M, (family, i)
        assert a.object_id == f"{family}-{i:04d}" and a.family == family
        # The centre of mass lies inside the bounding box.
        lo, hi = a.vertices_m.min(axis=0), a.vertices_m.max(axis=0)
        assert np.all(a.com_m >= lo) and np.all(a.com_m <= hi)


def test_variants_differ_and_seed_matters():
    a = make_procedural("bottle", 0, DEFAULT_CATALOG_SEED)
    b = make_procedural("bottle", 1, DEFAULT_CATALOG_SEED)
    c = make_procedural("bottle", 0, DEFAULT_CATALOG_SEED + 1)
    assert not np.allclose(a.extents_m, b.extents_m)
    assert not np.allclose(a.extents_m, c.extents_m)


def test_composite_centre_of_mass_is_volume_weighted():
    big = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    small = trimesh.creation.box(
        extents=(0.1, 0.1, 0.1), transform=trimesh.transformations.translation_matrix([0.1, 0, 0])
    )
    asset = asset_from_parts("x", "l_part", [big, small])
    # Equal volumes: centre of mass half-way, i.e. at the bounding-box centre.
    np.testing.assert_allclose(asset.com_m, 0.0, atol=1e-12)


def test_revolved_profile_is_a_closed_solid():
    mesh = revolve_profile(np.array([0.02, 0.03, 0.01]), np.array([0.0, 0.05, 0.1]), 32)
    assert mesh.is_watertight and mesh.volume > 0


def test_stable_poses_rest_on_the_plane_with_the_com_above_the_support():
    asset = make_procedural("box", 3, DEFAULT_CATALOG_SEED)
    transforms, probs = asset.stable_poses()
    assert np.isclose(probs.sum(), 1.0)
    assert np.all(np.diff(probs) <= 1e-12)
    for T in transforms:
        v = asset.vertices_m @ T[:3, :3].T + T[:3, 3]
        assert abs(v[:, 2].min()) < 1e-9
        com = T[:3, :3] @ asset.com_m + T[:3, 3]
        low = v[v[:, 2] < 1e-6]
        assert low[:, 0].min() - 1e-9 <= com[0] <= low[:, 0].max() + 1e-9
        assert low[:, 1].min() - 1e-9 <= com[1] <= low[:, 1].max() + 1e-9


def test_catalog_caches_and_rejects_unknown_ids():
    catalog = ObjectCatalog()
    assert catalog.get("plate-0002") is catalog.get("plate-0002")
    with pytest.raises(KeyError):
        catalog.get("teapot-0001")
    with pytest.raises(KeyError):
        catalog.get("ycb/003_cracker_box")  # real mesh without a mesh folder


@pytest.mark.realdata
def test_real_meshes_load_in_metres_with_a_centre_of_mass(mesh_dir):
    for spec in REAL_MESHES:
        asset = load_mesh_asset(spec, mesh_dir)
        assert 0.03 < asset.extents_m.max() < 0.25, spec.object_id
        lo, hi = asset.vertices_m.min(axis=0), asset.vertices_m.max(axis=0)
        assert np.all(asset.com_m > lo) and np.all(asset.com_m < hi)
    # Watertight YCB boxes get their exact centre of mass.
    box = load_mesh_asset(next(s for s in REAL_MESHES if "cracker" in s.object_id), mesh_dir)
    assert box.watertight
