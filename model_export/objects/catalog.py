"""The object catalogue: every object the generator may use, addressed by ``object_id``.

Procedural ids are ``"<family>-<index>"`` (``model_export.objects.procedural``); real
mesh ids are ``"<source>/<name>"`` (``model_export.objects.meshes``). Assets are built
on first use and cached per process, so a worker builds each object once.
"""

from __future__ import annotations

from pathlib import Path

from model_export.objects.asset import ObjectAsset
from model_export.objects.meshes import BIN_MESH, REAL_MESHES, MeshSpec, load_mesh_asset
from model_export.objects.procedural import FAMILIES, make_procedural

#: Seed of the procedural families' shapes. Part of an object's identity: changing it
#: changes what every procedural id means, so it is recorded in split.json.
DEFAULT_CATALOG_SEED = 20231


class ObjectCatalog:
    """Builds and caches ``ObjectAsset``s by id.

    Args:
        catalog_seed: seed of the procedural shapes.
        mesh_dir: folder of the real meshes (``../shared/data/meshes``); None disables
            real meshes and the bin.
    """

    def __init__(self, catalog_seed: int = DEFAULT_CATALOG_SEED, mesh_dir: Path | None = None):
        self.catalog_seed = int(catalog_seed)
        self.mesh_dir = Path(mesh_dir) if mesh_dir is not None else None
        self._cache: dict[str, ObjectAsset] = {}
        self._specs: dict[str, MeshSpec] = {s.object_id: s for s in (*REAL_MESHES, BIN_MESH)}

    def get(self, object_id: str) -> ObjectAsset:
        asset = self._cache.get(object_id)
        if asset is None:
            asset = self._build(object_id)
            self._cache[object_id] = asset
        return asset

    def bin(self) -> ObjectAsset:
        """The tote of bin scenes (needs ``mesh_dir``)."""
        return self.get(BIN_MESH.object_id)

    @property
    def has_bin(self) -> bool:
        return self.mesh_dir is not None and (self.mesh_dir / BIN_MESH.relpath).is_file()

    def _build(self, object_id: str) -> ObjectAsset:
        spec = self._specs.get(object_id)
        if spec is not None:
            if self.mesh_dir is None:
                raise KeyError(f"{object_id} is a real mesh but no mesh folder was given")
            return load_mesh_asset(spec, self.mesh_dir)
        family, _, index = object_id.rpartition("-")
        if family not in FAMILIES or not index.isdigit():
            raise KeyError(f"unknown object id {object_id!r}")
        return make_procedural(family, int(index), self.catalog_seed)
