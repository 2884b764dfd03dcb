"""Real object meshes from ``../shared/data/meshes`` (YCB scans, robosuite, pybullet).

Loading merges UV-seam duplicates, drops degenerate faces and tries to close holes. A
mesh that is then watertight gets its exact centre of mass; an open one (most of the
modelled meshes) gets the centre of mass of its convex hull, a robust estimate for the
solid, convex-ish objects here (cans, boxes, bottles). ``watertight`` records which.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from model_export.objects.asset import ObjectAsset

logger = logging.getLogger(__name__)

#: Shared data folder relative to the repository root.
_REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_MESH_DIR = _REPO_ROOT.parent / "shared" / "data" / "meshes"


@dataclass(frozen=True)
class MeshSpec:
    """A real mesh file: ``object_id`` and ``family`` (its source), path under the mesh
    folder, and the scale that turns its units into metres."""

    object_id: str
    family: str
    relpath: str
    scale: float = 1.0


_YCB = (
    "002_master_chef_can", "003_cracker_box", "004_sugar_box", "005_tomato_soup_can",
    "006_mustard_bottle", "007_tuna_fish_can", "008_pudding_box", "009_gelatin_box",
    "010_potted_meat_can", "035_power_drill",
)
_ROBOSUITE = ("bottle", "bread", "can", "cereal", "lemon", "milk")
#: The pybullet bunny is stored in arbitrary units (about 2 m tall); x0.1 gives ~20 cm.
BUNNY_SCALE = 0.1

#: Graspable real meshes (SOURCE.md of each folder gives units and origin).
REAL_MESHES: tuple[MeshSpec, ...] = (
    *(MeshSpec(f"ycb/{n}", "ycb", f"ycb/ply_converted/{n}.ply") for n in _YCB),
    *(MeshSpec(f"robosuite/{n}", "robosuite", f"robosuite/{n}.obj") for n in _ROBOSUITE),
    MeshSpec("pybullet/mug", "pybullet", "pybullet/mug.obj"),
    MeshSpec("pybullet/bunny", "pybullet", "pybullet/bunny.obj", BUNNY_SCALE),
)

#: The open tote used as the container of bin scenes (not a graspable object).
BIN_MESH = MeshSpec("bin/sdmaskrcnn_bin", "bin", "bin/sdmaskrcnn_bin.obj")


def available_real_meshes(mesh_dir: Path | None) -> tuple[MeshSpec, ...]:
    """The specs whose files exist under ``mesh_dir`` (empty when it is None/absent)."""
    if mesh_dir is None or not Path(mesh_dir).is_dir():
        return ()
    return tuple(s for s in REAL_MESHES if (Path(mesh_dir) / s.relpath).is_file())


def load_mesh_asset(spec: MeshSpec, mesh_dir: Path) -> ObjectAsset:
    """Load, repair and centre one real mesh (object frame: bounding-box centre at 0)."""
    loaded = trimesh.load(Path(mesh_dir) / spec.relpath, force="mesh", process=True)
    mesh = trimesh.Trimesh(loaded.vertices * spec.scale, loaded.faces, process=True)
    mesh.merge_vertices()
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    if not mesh.is_watertight:
        trimesh.repair.fill_holes(mesh)
    watertight = bool(mesh.is_watertight)
    if watertight:
        trimesh.repair.fix_normals(mesh)
        if mesh.volume <= 0:
            watertight = False
    com = mesh.center_mass if watertight else mesh.convex_hull.center_mass
    centre = 0.5 * (mesh.vertices.min(axis=0) + mesh.vertices.max(axis=0))
    logger.debug("loaded %s: %d faces, watertight=%s", spec.object_id, len(mesh.faces), watertight)
    return ObjectAsset(
        object_id=spec.object_id,
        family=spec.family,
        vertices_m=np.asarray(mesh.vertices - centre, np.float64),
        faces=np.asarray(mesh.faces, np.int32),
        com_m=np.asarray(com - centre, np.float64),
        watertight=watertight,
        source="mesh",
    )
