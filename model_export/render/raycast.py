"""CPU ray casting of a scene of triangle meshes (Open3D ``RaycastingScene``).

A ``Raycaster`` holds meshes in one frame (the base frame, metres); geometry index i is
the i-th mesh added. ``render_view`` produces the noiseless depth image of a pinhole
camera, with per-pixel hit points, outward normals and geometry index, using the same
pixel rays as the service's back-projection (``service.geometry.camera.pixel_rays``),
so a rendered depth back-projects exactly onto the surface it came from.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from service.geometry.camera import CameraIntrinsics, pixel_rays

#: Geometry index of "no hit".
NO_HIT = -1
_O3D_INVALID_ID = o3d.t.geometry.RaycastingScene.INVALID_ID


@dataclass(frozen=True)
class RayHits:
    """Results of casting N rays. ``t`` (N,) float32 is the ray parameter (inf = miss;
    metres when directions are unit), ``geometry`` (N,) int32 (``NO_HIT`` = miss),
    ``normals`` (N, 3) float32 face normals as stored (not flipped)."""

    t: np.ndarray
    geometry: np.ndarray
    normals: np.ndarray
    primitive: np.ndarray


class Raycaster:
    """Triangle meshes (V_i, 3) / (F_i, 3) in one frame; geometry index = insertion order."""

    def __init__(self, meshes: list[tuple[np.ndarray, np.ndarray]]):
        self._scene = o3d.t.geometry.RaycastingScene()
        self._id_to_index: dict[int, int] = {}
        for index, (vertices, faces) in enumerate(meshes):
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor(np.asarray(vertices, np.float32))
            mesh.triangle.indices = o3d.core.Tensor(np.asarray(faces, np.int32))
            gid = self._scene.add_triangles(mesh)
            self._id_to_index[int(gid)] = index
        ids = np.array(sorted(self._id_to_index), dtype=np.int64)
        self._lut = np.full(int(ids.max()) + 2 if len(ids) else 1, NO_HIT, np.int32)
        for gid, index in self._id_to_index.items():
            self._lut[gid] = index

    def _map_ids(self, raw: np.ndarray) -> np.ndarray:
        raw = raw.astype(np.int64)
        out = np.full(raw.shape, NO_HIT, np.int32)
        ok = raw != _O3D_INVALID_ID
        out[ok] = self._lut[raw[ok]]
        return out

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> RayHits:
        """Cast rays (N, 3) origins + t * directions (N, 3); first hit of each."""
        rays = np.concatenate([origins, directions], axis=-1).astype(np.float32).reshape(-1, 6)
        ans = self._scene.cast_rays(o3d.core.Tensor(rays))
        return RayHits(
            t=ans["t_hit"].numpy(),
            geometry=self._map_ids(ans["geometry_ids"].numpy()),
            normals=ans["primitive_normals"].numpy(),
            primitive=ans["primitive_ids"].numpy().astype(np.int64),
        )

    def occluded(
        self, origins: np.ndarray, directions: np.ndarray, tnear: float = 0.0, tfar: float = 1.0
    ) -> np.ndarray:
        """(N,) bool: something lies on origins + t * directions for tnear < t < tfar."""
        rays = np.concatenate([origins, directions], axis=-1).astype(np.float32).reshape(-1, 6)
        ans = self._scene.test_occlusions(o3d.core.Tensor(rays), tnear=tnear, tfar=tfar)
        return ans.numpy().astype(bool)

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest surface point of each query (N, 3): points (N, 3) float32, geometry
        index (N,) int32 and face normal (N, 3) float32 (as stored)."""
        ans = self._scene.compute_closest_points(
            o3d.core.Tensor(np.asarray(points, np.float32).reshape(-1, 3))
        )
        return (
            ans["points"].numpy(),
            self._map_ids(ans["geometry_ids"].numpy()),
            ans["primitive_normals"].numpy(),
        )


@dataclass(frozen=True)
class RenderedView:
    """Noiseless render of one camera. Images are (H, W[, 3]).

    ``depth_m`` float32 z-depth along the optical axis (NaN = no hit);
    ``points_base_m`` float32 hit points, base frame (NaN = no hit);
    ``normals_base`` float32 unit face normals, base frame, flipped to face the camera;
    ``geometry`` int32 geometry index (``NO_HIT`` = none);
    ``cos_incidence`` float32 cosine between the viewing ray and the normal (0 = grazing).
    """

    depth_m: np.ndarray
    points_base_m: np.ndarray
    normals_base: np.ndarray
    geometry: np.ndarray
    cos_incidence: np.ndarray


def render_view(
    raycaster: Raycaster, intrinsics: CameraIntrinsics, T_base_cam: np.ndarray
) -> RenderedView:
    """Ray-cast every pixel centre of ``intrinsics`` from the camera at ``T_base_cam``."""
    rays_cam = pixel_rays(intrinsics).reshape(-1, 3)
    norms = np.sqrt(np.einsum("ij,ij->i", rays_cam, rays_cam, dtype=np.float64))
    # dirs_base = R @ (ray / |ray|), column by column (much faster than (N,3) @ (3,3)).
    R = np.asarray(T_base_cam, np.float64)[:3, :3]
    unit = [rays_cam[:, k] / norms for k in range(3)]
    dirs_base = np.stack(
        [R[row, 0] * unit[0] + R[row, 1] * unit[1] + R[row, 2] * unit[2] for row in range(3)],
        axis=1,
    )
    origin = np.broadcast_to(T_base_cam[:3, 3], dirs_base.shape)
    hits = raycaster.cast(origin, dirs_base)
    hit = hits.geometry != NO_HIT
    t = np.where(hit, hits.t, np.nan).astype(np.float64)
    # z-depth = range / |ray at z=1|.
    depth = (t / norms).astype(np.float32)
    points = (origin + dirs_base * t[:, None]).astype(np.float32)
    normals = hits.normals.astype(np.float64)
    cos = -np.sum(normals * dirs_base, axis=1)
    flip = cos < 0
    normals[flip] *= -1.0
    cos = np.abs(cos)
    normals[~hit] = np.nan
    shape = (intrinsics.height, intrinsics.width)
    return RenderedView(
        depth_m=depth.reshape(shape),
        points_base_m=points.reshape(*shape, 3),
        normals_base=normals.astype(np.float32).reshape(*shape, 3),
        geometry=hits.geometry.reshape(shape),
        cos_incidence=np.where(hit, cos, 0.0).astype(np.float32).reshape(shape),
    )


#: Start shadow rays this far off the surface so they do not hit it again (metres).
SHADOW_RAY_OFFSET_M = 5e-4


def stereo_shadow_mask(
    raycaster: Raycaster, view: RenderedView, T_base_cam: np.ndarray, baseline_m: float
) -> np.ndarray:
    """(H, W) bool: surface points the second imager cannot see (stereo "shadow").

    The depth comes from the imager at the camera origin; the second viewpoint (the
    right imager of a stereo pair, or the projector of a structured-light sensor) sits
    at ``baseline_m`` along the camera x axis (negative: to the left). A point whose
    segment to it is blocked has no match, so the sensor reports no depth there. Zero
    baseline (time of flight) casts no shadow.
    """
    hit = view.geometry != NO_HIT
    shadow = np.zeros(hit.shape, dtype=bool)
    if baseline_m == 0 or not np.any(hit):
        return shadow
    right_base = T_base_cam[:3, 3] + baseline_m * T_base_cam[:3, 0]
    points = view.points_base_m[hit].astype(np.float64)
    normals = view.normals_base[hit].astype(np.float64)
    origins = points + SHADOW_RAY_OFFSET_M * normals
    shadow[hit] = raycaster.occluded(origins, right_base - origins, tnear=0.0, tfar=1.0)
    return shadow
