"""Pinhole camera with skew: intrinsics, per-pixel rays, back-projection and projection.

Conventions (API.md): pixel (u, v) = (column, row), 0-based, pixel centres at integer
coordinates; K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]. Back-projection of (u, v) at
depth z: y = (v - cy) / fy * z, x = (u - cx - s * (v - cy) / fy) / fx * z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from service.errors import InvalidFieldError

if TYPE_CHECKING:
    from service import schemas

#: Smallest focal length (pixels) we accept; below it the camera is not a camera.
MIN_FOCAL_PX = 1.0
#: Largest focal length (pixels) we accept (a 16k-pixel sensor behind a long lens).
MAX_FOCAL_PX = 1.0e6
#: Largest image side, pixels (matches the wire schema's limit).
MAX_IMAGE_SIDE_PX = 16384
#: The principal point may lie off the image (crops), but not further than this many
#: image sizes from its centre.
MAX_PRINCIPAL_OFFSET_IMAGES = 1.0
#: |skew| larger than this fraction of fx is not a physical sensor.
MAX_SKEW_FRACTION = 1.0
#: Cached ray grids (one per distinct intrinsics); a server sees a handful of cameras.
_RAY_CACHE_SIZE = 8


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels; ``width`` x ``height`` is the image size.

    Construction validates the values and raises ``InvalidFieldError`` naming the
    offending ``intrinsics.*`` field.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    skew: float = 0.0

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy", "skew"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise InvalidFieldError(
                    f"must be finite, got {value!r}", field=f"intrinsics.{name}"
                )
            object.__setattr__(self, name, value)
        for name in ("fx", "fy"):
            value = getattr(self, name)
            if not MIN_FOCAL_PX <= value <= MAX_FOCAL_PX:
                raise InvalidFieldError(
                    f"focal length must be in [{MIN_FOCAL_PX:g}, {MAX_FOCAL_PX:g}] pixels, "
                    f"got {value!r}",
                    field=f"intrinsics.{name}",
                )
        for name in ("width", "height"):
            value = getattr(self, name)
            if int(value) != value or not 0 < int(value) <= MAX_IMAGE_SIDE_PX:
                raise InvalidFieldError(
                    f"must be an integer in [1, {MAX_IMAGE_SIDE_PX}], got {value!r}",
                    field=f"intrinsics.{name}",
                )
            object.__setattr__(self, name, int(value))
        for name, size in (("cx", self.width), ("cy", self.height)):
            value = getattr(self, name)
            centre = (size - 1) / 2.0
            if abs(value - centre) > (0.5 + MAX_PRINCIPAL_OFFSET_IMAGES) * size:
                raise InvalidFieldError(
                    f"principal point {value!r} is far outside the {size}-pixel image",
                    field=f"intrinsics.{name}",
                )
        if abs(self.skew) > MAX_SKEW_FRACTION * self.fx:
            raise InvalidFieldError(
                f"|skew| must not exceed fx, got {self.skew!r}", field="intrinsics.skew"
            )

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the conventional name of the camera matrix
        """The 3x3 camera matrix, float64."""
        return np.array(
            [[self.fx, self.skew, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]],
            dtype=np.float64,
        )

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of the image these intrinsics describe."""
        return (self.height, self.width)

    @classmethod
    def from_schema(cls, intrinsics: schemas.Intrinsics) -> CameraIntrinsics:
        """From the wire schema ``service.schemas.Intrinsics``."""
        return cls(
            fx=intrinsics.fx,
            fy=intrinsics.fy,
            cx=intrinsics.cx,
            cy=intrinsics.cy,
            width=intrinsics.width,
            height=intrinsics.height,
            skew=intrinsics.skew,
        )

    @classmethod
    def from_matrix(cls, K: np.ndarray, width: int, height: int) -> CameraIntrinsics:
        """From a 3x3 camera matrix (e.g. a calibration text file) and the image size."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise InvalidFieldError(f"K must be 3x3, got shape {K.shape}", field="intrinsics")
        return cls(
            fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2],
            width=width, height=height, skew=K[0, 1],
        )


def check_image_shape(
    image: np.ndarray, intrinsics: CameraIntrinsics, *, what: str = "depth"
) -> None:
    """Raise ``InvalidFieldError`` unless ``image`` is 2-D of shape (height, width)."""
    if image.ndim != 2:
        raise InvalidFieldError(f"{what} image must be 2-D, got shape {image.shape}",
                                field="depth" if what == "depth" else what)
    height, width = image.shape
    # A depth image that disagrees with the intrinsics names the intrinsics field; any
    # other image (a mask) is the one at fault.
    depth = what == "depth"
    if width != intrinsics.width:
        raise InvalidFieldError(
            f"{what} image is {width} pixels wide but intrinsics.width is {intrinsics.width}",
            field="intrinsics.width" if depth else what,
        )
    if height != intrinsics.height:
        raise InvalidFieldError(
            f"{what} image is {height} pixels high but intrinsics.height is {intrinsics.height}",
            field="intrinsics.height" if depth else what,
        )


@lru_cache(maxsize=_RAY_CACHE_SIZE)
def _pixel_rays_cached(intrinsics: CameraIntrinsics) -> np.ndarray:
    v, u = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width].astype(np.float64)
    y = (v - intrinsics.cy) / intrinsics.fy
    x = (u - intrinsics.cx - intrinsics.skew * y) / intrinsics.fx
    rays = np.stack([x, y, np.ones_like(x)], axis=-1).astype(np.float32)
    rays.setflags(write=False)
    return rays


@lru_cache(maxsize=_RAY_CACHE_SIZE)
def _ray_planes_cached(intrinsics: CameraIntrinsics, stride: int) -> tuple[np.ndarray, np.ndarray]:
    rays = pixel_rays(intrinsics)[::stride, ::stride]
    planes = (np.ascontiguousarray(rays[..., 0]).reshape(-1),
              np.ascontiguousarray(rays[..., 1]).reshape(-1))
    for plane in planes:
        plane.setflags(write=False)
    return planes


@lru_cache(maxsize=_RAY_CACHE_SIZE)
def _strided_rays_cached(intrinsics: CameraIntrinsics, stride: int) -> np.ndarray:
    rays = np.ascontiguousarray(pixel_rays(intrinsics)[::stride, ::stride], dtype=np.float64)
    rays.setflags(write=False)
    return rays


def strided_rays(intrinsics: CameraIntrinsics, stride: int) -> np.ndarray:
    """``pixel_rays`` at every ``stride``-th pixel in each direction, a contiguous
    read-only (h, w, 3) float64 array (for grids computed in float64). Cached per
    intrinsics and stride."""
    return _strided_rays_cached(intrinsics, int(stride))


def ray_planes(intrinsics: CameraIntrinsics, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The x and y of ``pixel_rays`` at every ``stride``-th pixel, each a contiguous,
    read-only, flattened float32 array (z is 1). Cached per intrinsics and stride."""
    return _ray_planes_cached(intrinsics, int(stride))


def pixel_rays(intrinsics: CameraIntrinsics) -> np.ndarray:
    """Rays through every pixel centre, scaled to z = 1, camera frame.

    Returns a read-only (H, W, 3) float32 array; ``rays[v, u] * z`` is the camera-frame
    point (metres) of pixel (u, v) at depth z (metres). Cached per intrinsics.
    """
    return _pixel_rays_cached(intrinsics)


def valid_depth_mask(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) bool: True where depth is a reading (finite and > 0)."""
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth_m) & (depth_m > 0)


def backproject(
    depth_m: np.ndarray,
    intrinsics: CameraIntrinsics,
    *,
    mask: np.ndarray | None = None,
    stride: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project every valid depth pixel into the camera frame.

    Args:
        depth_m: (H, W) depth along the optical axis, metres; 0, NaN and +-inf are "no
            reading" and produce no point.
        intrinsics: must match the image size (else ``InvalidFieldError`` naming
            ``intrinsics.width`` / ``intrinsics.height``).
        mask: optional (H, W) bool; only True pixels are back-projected.
        stride: only pixels (u, v) with u and v multiples of it are back-projected
            (read straight from the strided image, not through a full-size mask).

    Returns:
        ``points_cam_m`` (N, 3) float32, camera frame, metres, in row-major pixel order;
        ``pixels_uv`` (N, 2) float32, the (u, v) of each point.
    """
    depth_m = np.asarray(depth_m)
    check_image_shape(depth_m, intrinsics)
    if mask is not None:
        check_image_shape(np.asarray(mask), intrinsics, what="mask")
    k = max(1, int(stride))
    sub = depth_m[::k, ::k]
    valid = valid_depth_mask(sub)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)[::k, ::k]
    flat = np.flatnonzero(valid)
    z = np.ascontiguousarray(sub).reshape(-1)[flat].astype(np.float32, copy=False)
    # Column by column from the cached strided ray planes (z of a ray is 1): 1-D takes
    # into contiguous arrays instead of a 2-D fancy index of the (H, W, 3) rays.
    rays_x, rays_y = ray_planes(intrinsics, k)
    points_cam_m = np.empty((len(flat), 3), dtype=np.float32)
    np.multiply(rays_x[flat], z, out=points_cam_m[:, 0])
    np.multiply(rays_y[flat], z, out=points_cam_m[:, 1])
    points_cam_m[:, 2] = z
    pixels_uv = np.empty((len(flat), 2), dtype=np.float32)
    pixels_uv[:, 0] = (flat % sub.shape[1]) * k
    pixels_uv[:, 1] = (flat // sub.shape[1]) * k
    return points_cam_m, pixels_uv


def pixels_in_mask(mask: np.ndarray, pixels_uv: np.ndarray) -> np.ndarray:
    """(K,) bool: each pixel (K, 2) [u, v], rounded, lies inside the image and inside
    ``mask`` (H, W) bool; outside the image or NaN: False."""
    uv = np.asarray(pixels_uv, np.float64).reshape(-1, 2)
    ok = np.isfinite(uv).all(axis=1)
    u = np.where(ok, np.rint(uv[:, 0]), -1).astype(np.int64)
    v = np.where(ok, np.rint(uv[:, 1]), -1).astype(np.int64)
    h, w = mask.shape
    inside = ok & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out = np.zeros(len(uv), dtype=bool)
    out[inside] = mask[v[inside], u[inside]]
    return out


def project(points_cam_m: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Project camera-frame points (N, 3), metres, to pixels (N, 2) [u, v] float64.

    Points with z <= 0 (behind the camera) project to NaN.
    """
    points = np.asarray(points_cam_m, dtype=np.float64).reshape(-1, 3)
    z = points[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_z = np.where(z > 0, 1.0 / z, np.nan)
    x_n = points[:, 0] * inv_z
    y_n = points[:, 1] * inv_z
    u = intrinsics.fx * x_n + intrinsics.skew * y_n + intrinsics.cx
    v = intrinsics.fy * y_n + intrinsics.cy
    return np.stack([u, v], axis=1)
