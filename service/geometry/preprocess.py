"""THE preprocessing pipeline shared by serving and by the training data engine.

depth image -> back-projection (valid readings in the depth range, pixel mask) ->
camera_to_base -> workspace box -> voxel downsampling -> outlier removal -> normals
(oriented toward the camera) -> ``Cloud``. A model's manifest carries the
``PreprocessParams`` it was trained with (``to_dict``/``from_dict``) so the service
prepares its input exactly as the trainer did.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from service.errors import InvalidFieldError
from service.geometry.camera import CameraIntrinsics, backproject, check_image_shape
from service.geometry.cloud import (
    box_mask,
    depth_range_mask,
    radius_outlier_mask,
    statistical_outlier_mask,
    voxel_downsample,
)
from service.geometry.normals import estimate_normals
from service.geometry.plane import find_support
from service.geometry.sampling import fps_with_padding
from service.geometry.transform import (
    is_identity,
    transform_directions,
    transform_points,
    validate_rigid,
)

OUTLIER_METHODS = ("statistical", "radius", "none")
#: "open3d": PCA normals of every point (Open3D hybrid search); "view": unit vectors
#: toward the camera, for consumers that estimate normals themselves where needed
#: (the analytic policy fits the cup footprint at its candidates only).
NORMAL_METHODS = ("open3d", "view")
#: Support search of ``support_removal_m``: RANSAC inlier distance, rounds, fixed seed.
SUPPORT_FIT_DISTANCE_M = 0.006
SUPPORT_RANSAC_ITERATIONS = 200
SUPPORT_RANSAC_SEED = 0


@dataclass(frozen=True)
class PreprocessParams:
    """Every knob of the pipeline; SI units (metres)."""

    #: [near, far] along the optical axis; readings outside are dropped.
    depth_range_m: tuple[float, float] = (0.1, 3.0)
    #: Back-project every k-th pixel in each direction before voxelising (1: all);
    #: worth it when the voxel spans several pixels.
    pixel_stride: int = 1
    #: Voxel edge of the downsampling grid (camera frame); 0 disables it.
    voxel_size_m: float = 0.005
    #: "statistical", "radius" or "none".
    outlier_method: str = "statistical"
    outlier_num_neighbors: int = 12
    outlier_std_ratio: float = 3.0
    outlier_radius_m: float = 0.015
    outlier_min_neighbors: int = 3
    #: Normal estimation: hybrid search radius and neighbour cap.
    normal_radius_m: float = 0.015
    normal_max_nn: int = 30
    normal_method: str = "open3d"
    #: Points given to the learned network (FPS order).
    num_points: int = 2048
    #: Drop the support (table, bin floor: ``plane.find_support`` on the cloud) and every
    #: point less than this far above it, so the network's points fall on the objects;
    #: 0 keeps the support. When no support is found, or nothing would be left, the
    #: cloud is kept whole.
    support_removal_m: float = 0.0

    def __post_init__(self) -> None:
        near, far = (float(v) for v in self.depth_range_m)
        object.__setattr__(self, "depth_range_m", (near, far))
        if not 0.0 <= near < far:
            raise ValueError(f"depth_range_m must be 0 <= near < far, got {self.depth_range_m}")
        if self.outlier_method not in OUTLIER_METHODS:
            raise ValueError(f"outlier_method must be one of {OUTLIER_METHODS}")
        if self.normal_method not in NORMAL_METHODS:
            raise ValueError(f"normal_method must be one of {NORMAL_METHODS}")
        if self.pixel_stride < 1:
            raise ValueError("pixel_stride must be >= 1")
        if self.voxel_size_m < 0 or self.normal_radius_m <= 0 or self.num_points <= 0:
            raise ValueError("voxel_size_m >= 0, normal_radius_m > 0 and num_points > 0 needed")
        if self.support_removal_m < 0:
            raise ValueError("support_removal_m must be >= 0")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        out = asdict(self)
        out["depth_range_m"] = list(self.depth_range_m)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PreprocessParams:
        """Inverse of ``to_dict``; unknown keys are an error (a typo must not pass)."""
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown preprocess parameters: {sorted(unknown)}")
        kwargs = dict(data)
        if "depth_range_m" in kwargs:
            kwargs["depth_range_m"] = tuple(kwargs["depth_range_m"])
        return cls(**kwargs)


@dataclass
class Cloud:
    """A preprocessed observation. Per-point arrays are (N, .) and aligned row by row.

    ``points_*_m`` float32 metres; ``normals_*`` float32 unit, outward (toward the
    camera); ``pixels_uv`` float32 (u, v) of each point in the input image. ``frame``
    is "camera" when ``T_base_cam`` is the identity (no extrinsics given), else "base".
    ``depth_m`` and ``valid_mask`` keep the full-resolution observation (every reading
    in the depth range, before ROI, workspace and downsampling) for consumers that need
    the dense surface, e.g. the analytic suction scorer.
    """

    points_cam_m: np.ndarray
    points_base_m: np.ndarray
    normals_cam: np.ndarray
    normals_base: np.ndarray
    pixels_uv: np.ndarray
    T_base_cam: np.ndarray
    frame: str
    intrinsics: CameraIntrinsics | None = None
    depth_m: np.ndarray | None = None
    valid_mask: np.ndarray | None = None
    num_valid_pixels: int = 0
    #: Unit normal (3,) of the support the pipeline removed, camera frame, toward the
    #: camera; None when it removed none.
    support_normal_cam: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.points_cam_m.shape[0])

    def select(self, indices: np.ndarray) -> Cloud:
        """A cloud of the given rows (index array or bool mask), same frame and image."""
        return Cloud(
            points_cam_m=self.points_cam_m[indices],
            points_base_m=self.points_base_m[indices],
            normals_cam=self.normals_cam[indices],
            normals_base=self.normals_base[indices],
            pixels_uv=self.pixels_uv[indices],
            T_base_cam=self.T_base_cam,
            frame=self.frame,
            intrinsics=self.intrinsics,
            depth_m=self.depth_m,
            valid_mask=self.valid_mask,
            num_valid_pixels=self.num_valid_pixels,
            support_normal_cam=self.support_normal_cam,
        )


def _elapsed_ms(start: float) -> float:
    return (time.perf_counter() - start) * 1e3


def preprocess(
    depth_m: np.ndarray,
    intrinsics: CameraIntrinsics,
    T_base_cam: np.ndarray,
    params: PreprocessParams,
    *,
    mask: np.ndarray | None = None,
    workspace: tuple[np.ndarray, np.ndarray] | None = None,
    depth_range: tuple[float, float] | None = None,
    timings: dict[str, float] | None = None,
) -> Cloud:
    """Depth image -> ``Cloud`` (see module docstring).

    Args:
        depth_m: (H, W) float depth along the optical axis, metres; 0/NaN/inf = none.
        intrinsics: must match the image size.
        T_base_cam: (4, 4) rigid camera-to-base transform (validated here).
        params: the pipeline's knobs.
        mask: (H, W) bool ROI, True = may be grasped.
        workspace: (min, max) box in the base frame, metres.
        depth_range: overrides ``params.depth_range_m`` for this call.
        timings: if given, receives milliseconds under "backproject", "preprocess" and
            "normals".

    An empty result (no valid pixel, empty ROI) is a ``Cloud`` of zero points, not an
    error; malformed inputs raise ``InvalidFieldError``.
    """
    timings = timings if timings is not None else {}
    start = time.perf_counter()
    T = validate_rigid(T_base_cam)
    depth_m = np.asarray(depth_m)
    check_image_shape(depth_m, intrinsics)
    if depth_m.dtype != np.float32:
        depth_m = depth_m.astype(np.float32)
    near, far = depth_range if depth_range is not None else params.depth_range_m
    valid = depth_range_mask(depth_m, near, far)
    num_valid = int(valid.sum())
    pick = valid
    # With support removal the support is found on the whole (workspace) view, as in
    # training, and the ROI applies afterwards: a mask around one object must not make
    # that object's top face look like the table.
    late_mask = None
    if mask is not None:
        mask = np.asarray(mask)
        check_image_shape(mask, intrinsics, what="mask")
        if params.support_removal_m > 0:
            late_mask = mask.astype(bool)
        else:
            pick = valid & mask.astype(bool)
    points_cam, pixels_uv = backproject(depth_m, intrinsics, mask=pick,
                                        stride=params.pixel_stride)
    timings["backproject"] = _elapsed_ms(start)

    start = time.perf_counter()
    points_base = None
    if workspace is not None:
        lo, hi = (np.asarray(b, dtype=np.float64).reshape(3) for b in workspace)
        if np.any(lo >= hi):
            raise InvalidFieldError("min must be below max on every axis", field="workspace")
        points_base = transform_points(T, points_cam)
        inside = box_mask(points_base, lo, hi)
        points_cam, pixels_uv = points_cam[inside], pixels_uv[inside]
        points_base = points_base[inside]
    keep = voxel_downsample(points_cam, params.voxel_size_m)
    points_cam, pixels_uv = points_cam[keep], pixels_uv[keep]
    # Without a workspace, into the base frame after the downsampling: the same values,
    # for a fifth of the points.
    points_base = transform_points(T, points_cam) if points_base is None else points_base[keep]
    if params.outlier_method == "statistical":
        inlier = statistical_outlier_mask(
            points_cam, params.outlier_num_neighbors, params.outlier_std_ratio
        )
    elif params.outlier_method == "radius":
        inlier = radius_outlier_mask(
            points_cam, params.outlier_radius_m, params.outlier_min_neighbors
        )
    else:
        inlier = None
    if inlier is not None:
        points_cam, points_base = points_cam[inlier], points_base[inlier]
        pixels_uv = pixels_uv[inlier]
    support_normal = None
    if params.support_removal_m > 0 and len(points_cam) >= 3:
        up_cam = None if is_identity(T) else T[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        keep, support_normal = off_support_mask(points_cam, up_cam, params.support_removal_m)
        points_cam, points_base, pixels_uv = points_cam[keep], points_base[keep], pixels_uv[keep]
    if late_mask is not None:
        uv = pixels_uv.astype(np.int64)
        inside_roi = late_mask[uv[:, 1], uv[:, 0]]
        points_cam, points_base = points_cam[inside_roi], points_base[inside_roi]
        pixels_uv = pixels_uv[inside_roi]
    timings["preprocess"] = _elapsed_ms(start)

    start = time.perf_counter()
    if params.normal_method == "open3d":
        normals_cam = estimate_normals(points_cam, params.normal_radius_m, params.normal_max_nn)
    else:
        norm = np.maximum(np.linalg.norm(points_cam, axis=1, keepdims=True), 1e-12)
        normals_cam = (-points_cam / norm).astype(np.float32)
    normals_base = transform_directions(T, normals_cam)
    timings["normals"] = _elapsed_ms(start)

    return Cloud(
        points_cam_m=points_cam.astype(np.float32, copy=False),
        points_base_m=points_base.astype(np.float32, copy=False),
        normals_cam=normals_cam,
        normals_base=normals_base.astype(np.float32, copy=False),
        pixels_uv=pixels_uv,
        T_base_cam=T,
        frame="camera" if is_identity(T) else "base",
        intrinsics=intrinsics,
        depth_m=depth_m,
        valid_mask=valid,
        num_valid_pixels=num_valid,
        support_normal_cam=support_normal,
    )


def off_support_mask(
    points_cam_m: np.ndarray, up_cam: np.ndarray | None, height_m: float
) -> tuple[np.ndarray, np.ndarray | None]:
    """(N,) bool, the points more than ``height_m`` above the support of the cloud, and
    the support's unit normal (camera frame, toward the camera), or all True and None
    when there is no support (or nothing above it). The RANSAC seed is fixed, so the
    same cloud always gives the same answer."""
    rng = np.random.default_rng(SUPPORT_RANSAC_SEED)
    plane = find_support(points_cam_m, up_cam, SUPPORT_FIT_DISTANCE_M, rng,
                         iterations=SUPPORT_RANSAC_ITERATIONS)
    everything = np.ones(len(points_cam_m), dtype=bool)
    if plane is None:
        return everything, None
    keep = plane.signed_distance(points_cam_m) > height_m
    if not keep.any():
        return everything, None
    return keep, plane.normal.astype(np.float32)


def sample_network_input(
    cloud: Cloud, num_points: int, rng: np.random.Generator | None = None
) -> np.ndarray:
    """``num_points`` indices into ``cloud`` in FPS order (start drawn from ``rng``).

    With fewer points than ``num_points`` the FPS order of all points is repeated
    cyclically (every prefix up to the cloud size is still an FPS prefix). An empty
    cloud gives an empty array.
    """
    return fps_with_padding(cloud.points_cam_m, num_points, rng)
