"""Analytic depth rendering of simple scenes (a table plane, boxes, upright cylinders).

Used by tests and the benchmark to produce depth images whose geometry is known in
closed form: each pixel's ray is intersected exactly with every primitive (base frame,
+z up) and the nearest hit's camera-frame z is the depth.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from service.geometry.camera import CameraIntrinsics, pixel_rays


@dataclass(frozen=True)
class Box:
    """Axis-aligned box in the base frame: centre and full side lengths, metres."""

    center_m: tuple[float, float, float]
    size_m: tuple[float, float, float]


@dataclass(frozen=True)
class Cylinder:
    """Upright (axis along base +z) capped cylinder standing on z = ``base_z_m``."""

    center_xy_m: tuple[float, float]
    radius_m: float
    height_m: float
    base_z_m: float = 0.0


@dataclass(frozen=True)
class Scene:
    """A table plane z = ``table_z_m`` (base frame) with objects on it."""

    table_z_m: float = 0.0
    boxes: tuple[Box, ...] = ()
    cylinders: tuple[Cylinder, ...] = field(default_factory=tuple)


def look_at(eye_m: np.ndarray, target_m: np.ndarray) -> np.ndarray:
    """T_base_cam of a camera at ``eye_m`` looking at ``target_m`` (base frame, +z up).

    The optical axis (+z_cam) points at the target; image +x is kept horizontal.
    """
    eye = np.asarray(eye_m, dtype=np.float64)
    z = np.asarray(target_m, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0])
    x = np.cross(z, up) if abs(z @ up) < 0.999 else np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def _hit_box(origin: np.ndarray, dirs: np.ndarray, box: Box) -> np.ndarray:
    lo = np.asarray(box.center_m) - np.asarray(box.size_m) / 2
    hi = np.asarray(box.center_m) + np.asarray(box.size_m) / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        t1 = (lo - origin) * inv
        t2 = (hi - origin) * inv
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (t_near <= t_far) & (t_near > 0)
    return np.where(hit, t_near, np.inf)


def _hit_cylinder(origin: np.ndarray, dirs: np.ndarray, cyl: Cylinder) -> np.ndarray:
    cx, cy = cyl.center_xy_m
    ox, oy = origin[0] - cx, origin[1] - cy
    dx, dy, dz = dirs[:, 0], dirs[:, 1], dirs[:, 2]
    a = dx * dx + dy * dy
    b = 2 * (ox * dx + oy * dy)
    c = ox * ox + oy * oy - cyl.radius_m**2
    disc = b * b - 4 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        t_side = (-b - np.sqrt(disc)) / (2 * a)
    z_side = origin[2] + t_side * dz
    top = cyl.base_z_m + cyl.height_m
    side_ok = (disc >= 0) & (t_side > 0) & (z_side >= cyl.base_z_m) & (z_side <= top)
    best = np.where(side_ok, t_side, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_cap = (top - origin[2]) / dz
    px = ox + t_cap * dx
    py = oy + t_cap * dy
    cap_ok = (t_cap > 0) & (px * px + py * py <= cyl.radius_m**2)
    return np.minimum(best, np.where(cap_ok, t_cap, np.inf))


def random_rigid_transform(rng: np.random.Generator, max_translation_m: float = 2.0
                           ) -> np.ndarray:
    """A random proper rigid transform (4, 4) float64: a uniformly random rotation
    (det +1) and a translation uniform in ±``max_translation_m`` on each axis."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    T = np.eye(4)
    T[:3, :3] = q
    T[:3, 3] = rng.uniform(-max_translation_m, max_translation_m, 3)
    return T


def render_depth(
    scene: Scene, intrinsics: CameraIntrinsics, T_base_cam: np.ndarray
) -> np.ndarray:
    """(H, W) float32 depth (camera z, metres) of ``scene``; NaN where nothing is hit."""
    rays_cam = pixel_rays(intrinsics).reshape(-1, 3).astype(np.float64)
    R = T_base_cam[:3, :3]
    origin = T_base_cam[:3, 3]
    dirs = rays_cam @ R.T  # base-frame direction with camera-z component 1
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (scene.table_z_m - origin[2]) / dirs[:, 2]
    t = np.where(t > 0, t, np.inf)
    for box in scene.boxes:
        t = np.minimum(t, _hit_box(origin, dirs, box))
    for cyl in scene.cylinders:
        t = np.minimum(t, _hit_cylinder(origin, dirs, cyl))
    # Rays are scaled to camera z = 1, so the ray parameter is the depth itself.
    depth = np.where(np.isfinite(t), t, np.nan).astype(np.float32)
    return depth.reshape(intrinsics.height, intrinsics.width)


def box_and_cylinder_scene() -> Scene:
    """The standard test/benchmark scene: a 20 x 15 x 10 cm box and a 4 cm-radius,
    12 cm-high can on a table at z = 0 (base frame)."""
    return Scene(
        table_z_m=0.0,
        boxes=(Box(center_m=(0.0, 0.0, 0.05), size_m=(0.20, 0.15, 0.10)),),
        cylinders=(Cylinder(center_xy_m=(0.18, 0.10), radius_m=0.04, height_m=0.12),),
    )
