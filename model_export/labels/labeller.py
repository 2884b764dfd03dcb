"""Per-point suction labels on the TRUE geometry, with the service's own scorer.

For each network input point (an observation, with noise) we find the true surface
point it stands for: the noiseless ray hit through its pixel, or, where that is far
from the observation (a flying pixel, a shadow edge), the nearest point of the true
meshes. The cup then approaches that point along the TRUE outward normal, and
``service.scoring.suction.score_suction`` judges it (METHOD.md §7) on local ray-cast
samples of the true meshes (``labels.surface``: each contact's own polar ray pattern),
with the object's true centre of mass
and gravity along base -z. Points on the support (table, bin) are not objects: they get
quality, seal and wrench 0 and no collision, without being scored.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model_export.labels.surface import LocalSurface, local_surface_samples
from model_export.render.raycast import NO_HIT, RenderedView
from model_export.scenes.scene import Scene
from service.scoring.suction import SurfaceIndex, score_suction
from service.types import DEFAULT_CUP_RADIUS_M

#: Gravity direction in the base frame (base z up).
GRAVITY_BASE = (0.0, 0.0, -1.0)
#: An observation farther than this from its pixel's true hit is relabelled from the
#: nearest true surface point instead (metres).
PIXEL_HIT_TOLERANCE_M = 0.01
#: Default positive threshold on quality (reported in the dataset card).
DEFAULT_POSITIVE_THRESHOLD = 0.5


@dataclass(frozen=True)
class PointLabels:
    """Labels of N points; arrays (N,) or (N, 3), base frame."""

    quality: np.ndarray  # float32
    seal: np.ndarray  # float32
    wrench: np.ndarray  # float32
    collision: np.ndarray  # bool
    true_points_base_m: np.ndarray  # float32 (N, 3)
    true_normals_base: np.ndarray  # float32 (N, 3), unit, outward
    instance_ids: np.ndarray  # int16, -1 = support


def true_surface_points(
    scene: Scene, view: RenderedView, points_base_m: np.ndarray, pixels_uv: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The true surface point, outward normal and geometry index of each observation.

    Args:
        scene, view: the scene and its noiseless render from the same camera.
        points_base_m: (N, 3) observed points, base frame.
        pixels_uv: (N, 2) their pixels.
    Returns:
        points (N, 3) float64, unit normals (N, 3) float64 facing the camera, geometry
        (N,) int32 (index into ``scene.mesh_list()``).
    """
    obs = np.asarray(points_base_m, np.float64)
    uv = np.rint(np.asarray(pixels_uv)).astype(np.int64)
    h, w = view.depth_m.shape
    u = np.clip(uv[:, 0], 0, w - 1)
    v = np.clip(uv[:, 1], 0, h - 1)
    geometry = view.geometry[v, u].astype(np.int32)
    points = view.points_base_m[v, u].astype(np.float64)
    normals = view.normals_base[v, u].astype(np.float64)
    with np.errstate(invalid="ignore"):
        far = np.linalg.norm(points - obs, axis=1) > PIXEL_HIT_TOLERANCE_M
    redo = (geometry == NO_HIT) | far | ~np.isfinite(points).all(axis=1)
    if np.any(redo):
        p, g, n = scene.raycaster().closest(obs[redo])
        n = n.astype(np.float64)
        to_cam = scene.T_base_cam[:3, 3] - p
        n[np.sum(n * to_cam, axis=1) < 0] *= -1.0
        points[redo], geometry[redo], normals[redo] = p, g, n
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return points, normals, geometry


def score_contacts(
    scene: Scene,
    contacts_m: np.ndarray,
    normals: np.ndarray,
    instance_ids: np.ndarray,
    cup_radius_m: float = DEFAULT_CUP_RADIUS_M,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Score suction at true contacts (M, 3) approached along -``normals`` (M, 3, unit,
    outward), lifting instance ``instance_ids`` (M,) (-1 = support: not scored, 0).

    Returns (quality, seal, wrench) float32 (M,) and collision bool (M,).
    """
    num = len(contacts_m)
    quality = np.zeros(num, np.float32)
    seal = np.zeros(num, np.float32)
    wrench = np.zeros(num, np.float32)
    collision = np.zeros(num, bool)
    on_object = np.flatnonzero(np.asarray(instance_ids) >= 0)
    if len(on_object) == 0:
        return quality, seal, wrench, collision
    contacts = np.asarray(contacts_m, np.float64)[on_object]
    n = np.asarray(normals, np.float64)[on_object]
    samples = local_surface_samples(scene.raycaster(), contacts, n, cup_radius_m)
    coms = np.array([o.com_base_m for o in scene.objects])[np.asarray(instance_ids)[on_object]]
    scores = score_suction(
        LocalSurface(samples),
        samples.contacts_m,
        -n,
        coms,
        GRAVITY_BASE,
        cup_radius_m,
        obstacles=SurfaceIndex(samples.obstacle_points),
        # One batch, so the seal check queries exactly the sampled contacts in order.
        chunk=max(len(contacts), 1),
    )
    quality[on_object] = scores.quality
    seal[on_object] = scores.seal
    wrench[on_object] = scores.wrench
    collision[on_object] = scores.collision > 0
    return quality, seal, wrench, collision


def label_points(
    scene: Scene,
    view: RenderedView,
    points_base_m: np.ndarray,
    pixels_uv: np.ndarray,
    cup_radius_m: float = DEFAULT_CUP_RADIUS_M,
) -> PointLabels:
    """Suction labels of observed points (N, 3) with pixels (N, 2); see module doc."""
    true_pts, true_n, geometry = true_surface_points(scene, view, points_base_m, pixels_uv)
    instance = scene.instance_of_geometry(geometry)
    quality, seal, wrench, collision = score_contacts(
        scene, true_pts, true_n, instance, cup_radius_m
    )
    return PointLabels(
        quality=quality,
        seal=seal,
        wrench=wrench,
        collision=collision,
        true_points_base_m=true_pts.astype(np.float32),
        true_normals_base=true_n.astype(np.float32),
        instance_ids=instance,
    )
