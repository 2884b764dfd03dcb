"""An object the data engine can place in a scene: a triangle mesh with its identity.

Every object has a stable ``object_id`` (same id, same geometry, on every machine) and a
``family`` (the procedural family, or the real-mesh source), which the object split
(``model_export.dataset.splits``) uses to hold out whole families.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

#: Stable poses less likely than this (quasi-static probability) are not used.
MIN_STABLE_POSE_PROBABILITY = 0.02
#: At most this many stable poses are kept per object (the most likely ones).
MAX_STABLE_POSES = 8


@dataclass(eq=False)
class ObjectAsset:
    """A rigid object in its own frame (metres).

    Attributes:
        object_id: stable identifier, e.g. ``"box-0007"`` or ``"ycb/003_cracker_box"``.
        family: procedural family name or real-mesh source (``"ycb"``, ...).
        vertices_m: (V, 3) float64 vertex positions, object frame, metres.
        faces: (F, 3) int32 triangle indices.
        com_m: (3,) float64 centre of mass, object frame (uniform density).
        watertight: whether the mesh encloses a volume (else ``com_m`` is estimated).
        source: ``"procedural"`` or ``"mesh"``.
    """

    object_id: str
    family: str
    vertices_m: np.ndarray
    faces: np.ndarray
    com_m: np.ndarray
    watertight: bool
    source: str = "procedural"
    _stable: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    @property
    def extents_m(self) -> np.ndarray:
        """(3,) axis-aligned bounding-box size in the object frame, metres."""
        return self.vertices_m.max(axis=0) - self.vertices_m.min(axis=0)

    def to_trimesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.vertices_m, self.faces, process=False)

    def stable_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Resting poses on a horizontal plane z = 0 (cached).

        Returns ``(T_plane_obj, probability)``: (K, 4, 4) float64 transforms that put the
        object on the plane z = 0 (lowest vertex at z = 0, +z up), and (K,) float64
        quasi-static probabilities summing to 1, most likely first. Computed on the
        convex hull with the centre of mass ``com_m`` (trimesh's quasi-static model).
        """
        if self._stable is None:
            mesh = self.to_trimesh()
            transforms, probs = trimesh.poses.compute_stable_poses(
                mesh, center_mass=self.com_m, sigma=0.0, n_samples=1
            )
            keep = probs >= MIN_STABLE_POSE_PROBABILITY
            if not np.any(keep):
                keep = probs >= probs.max()
            transforms = transforms[keep][:MAX_STABLE_POSES]
            probs = probs[keep][:MAX_STABLE_POSES]
            for T in transforms:
                lowest = (self.vertices_m @ T[:3, :3].T + T[:3, 3])[:, 2].min()
                T[2, 3] -= lowest
            self._stable = (np.asarray(transforms, np.float64), probs / probs.sum())
        return self._stable


def asset_from_parts(
    object_id: str, family: str, parts: list[trimesh.Trimesh], source: str = "procedural"
) -> ObjectAsset:
    """Join disjoint watertight parts into one asset.

    The parts may touch but must not overlap: the centre of mass is the volume-weighted
    mean of the parts' centres of mass, which is exact only for disjoint solids. The
    joined mesh has internal faces where parts touch; rays from outside never hit them.
    """
    volumes = np.array([p.volume for p in parts])
    if np.any(volumes <= 0):
        raise ValueError(f"{object_id}: every part must be a closed, outward-facing solid")
    coms = np.array([p.center_mass for p in parts])
    com = (coms * volumes[:, None]).sum(axis=0) / volumes.sum()
    joined = trimesh.util.concatenate(parts)
    # Object frame: centre of the bounding box at the origin.
    centre = 0.5 * (joined.vertices.min(axis=0) + joined.vertices.max(axis=0))
    return ObjectAsset(
        object_id=object_id,
        family=family,
        vertices_m=np.asarray(joined.vertices - centre, np.float64),
        faces=np.asarray(joined.faces, np.int32),
        com_m=np.asarray(com - centre, np.float64),
        watertight=len(parts) == 1 and bool(parts[0].is_watertight),
        source=source,
    )
