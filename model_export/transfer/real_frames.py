"""Real depth frames with object masks (``../shared/data/depth``; each folder's
SOURCE.md gives units, intrinsics and extrinsics).

- ``gqcnn_primesense``: 5 frames, float32 metres (H, W, 1), calibrated extrinsics
  (``primesense.tf``), given masks (``segmask_N.png``);
- ``apc_shelf``: 5 frames, uint16 deci-mm bit-rotated by 3, calibrated extrinsics
  (``cam.info.txt``), given masks (``segm/`` > 0);
- ``arc_robot_vision/suction_demo``: 1 frame, uint16 deci-mm, no extrinsics (identity),
  mask from the empty tote;
- ``arc_robot_vision/parallel_jaw_demo``: 2 frames, uint16 deci-mm, calibrated
  extrinsics (``camera-N.pose.txt``), masks from the empty bin.

A frame without a given mask gets one from its empty-scene frame (``difference_mask``):
a pixel is an object where it reads more than ``DIFFERENCE_M`` nearer than every
empty-scene reading within ``DIFFERENCE_WINDOW_PX`` (one pixel of registration noise
is not an object), after filling the empty frame's holes from their nearest reading;
specks are opened away and components under ``MIN_COMPONENT_PX`` dropped. Only what
lies in the container counts (``container_interior``: above the empty frame's floor,
the dominant plane's largest image region, and over that floor's convex hull), since
things that changed beside the tote are not what the cell picks from. No extrinsics
are used for it, so the check against a frame's calibrated bin position is independent.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from scipy import ndimage
from scipy.spatial import Delaunay

from service.geometry.camera import CameraIntrinsics, backproject, pixels_in_mask
from service.geometry.plane import dominant_plane

#: The shared real-data folder relative to the repository root.
DEFAULT_DEPTH_DIR = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "depth"
#: Deci-millimetre PNGs (ARC, APC).
DECI_MM_M = 1e-4
#: APC depth PNGs are circularly shifted right by this many bits (SOURCE.md).
APC_BIT_ROTATION = 3
#: Nearer than the empty scene by this much is an object: 5 mm, ten times the frames'
#: plane-fit residual (SOURCE.md), and under the 1 cm thickness of the scissors in the
#: parallel-jaw bin, which a 1 cm threshold left out of the mask.
DIFFERENCE_M = 0.005
DIFFERENCE_WINDOW_PX = 2
MIN_COMPONENT_PX = 150
#: Floor plane of the empty container: RANSAC inlier distance and seed; things count as
#: inside up to this height above it, and this far beyond the floor's hull (metres).
FLOOR_FIT_M = 0.01
FLOOR_SEED = 0
CONTAINER_HEIGHT_M = 0.35
CONTAINER_MARGIN_M = 0.02
GQCNN_FRAMES = (5, 6, 7, 8, 9)
APC_FRAMES = (0, 3, 6, 9, 12)
PARALLEL_JAW_CAMERAS = (0, 1)


@dataclass(frozen=True)
class RealFrame:
    """One real frame: depth (H, W) float32 metres (NaN = none), intrinsics,
    ``T_base_cam`` (identity where the data has no extrinsics), the object mask (H, W)
    bool, and how the extrinsics and the mask were obtained."""

    name: str
    depth_m: np.ndarray
    intrinsics: CameraIntrinsics
    T_base_cam: np.ndarray
    object_mask: np.ndarray
    extrinsics: str  # "calibrated" | "identity"
    mask_source: str  # "given" | "background difference"


def _nan_zero(depth_m: np.ndarray) -> np.ndarray:
    depth = np.asarray(depth_m, np.float32)
    return np.where(depth > 0, depth, np.nan).astype(np.float32)


def read_deci_mm_png(path: Path, bit_rotation: int = 0) -> np.ndarray:
    """(H, W) float32 metres from a 16-bit deci-millimetre PNG (0 = none), undoing a
    circular right shift by ``bit_rotation`` bits."""
    raw = np.asarray(Image.open(path)).astype(np.uint32)
    if bit_rotation:
        right, left = np.uint32(bit_rotation), np.uint32(16 - bit_rotation)
        raw = ((raw >> right) | (raw << left)) & np.uint32(0xFFFF)
    return _nan_zero(raw.astype(np.float32) * DECI_MM_M)


def rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def container_interior(depth_m: np.ndarray, empty_m: np.ndarray,
                       intrinsics: CameraIntrinsics) -> np.ndarray:
    """(H, W) bool: pixels of ``depth_m`` whose point lies in the container of the empty
    frame ``empty_m``: at most ``CONTAINER_HEIGHT_M`` above its floor and over the
    floor's convex hull grown by ``CONTAINER_MARGIN_M`` (see module doc)."""
    out = np.zeros(depth_m.shape, dtype=bool)
    points_e, pixels_e = backproject(empty_m, intrinsics)
    plane = dominant_plane(points_e, FLOOR_FIT_M, np.random.default_rng(FLOOR_SEED))
    if plane is None:
        return out
    floor = np.zeros(depth_m.shape, dtype=bool)
    uv = pixels_e[plane.inliers].astype(np.int64)
    floor[uv[:, 1], uv[:, 0]] = True
    labels, count = ndimage.label(ndimage.binary_opening(floor, iterations=2))
    if count == 0:
        return out
    largest = labels == np.argmax(np.bincount(labels.ravel())[1:]) + 1
    normal = plane.normal
    e1 = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    on_floor = largest[uv[:, 1], uv[:, 0]]
    floor_2d = points_e[plane.inliers][on_floor] @ np.stack([e1, e2], axis=1)
    centre = floor_2d.mean(axis=0)
    # Grow the hull by the margin: push every floor point out from the centre.
    radial = floor_2d - centre
    length = np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)
    hull = Delaunay(floor_2d + radial / length * CONTAINER_MARGIN_M)
    points, pixels = backproject(depth_m, intrinsics)
    # Height above the floor, on the camera's side of it.
    toward_camera = np.sign(plane.offset) if plane.offset != 0 else 1.0
    height = plane.signed_distance(points) * toward_camera
    inside = (hull.find_simplex(points @ np.stack([e1, e2], axis=1)) >= 0) \
        & (height > -FLOOR_FIT_M) & (height < CONTAINER_HEIGHT_M)
    uv = pixels[inside].astype(np.int64)
    out[uv[:, 1], uv[:, 0]] = True
    return out


def difference_mask(depth_m: np.ndarray, empty_m: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels nearer than the empty scene (see module doc)."""
    empty = np.asarray(empty_m, np.float64)
    missing = ~np.isfinite(empty)
    if missing.all():
        return np.zeros(empty.shape, dtype=bool)
    nearest = ndimage.distance_transform_edt(missing, return_distances=False,
                                             return_indices=True)
    filled = empty[tuple(nearest)]
    nearest_empty = ndimage.minimum_filter(filled, size=2 * DIFFERENCE_WINDOW_PX + 1)
    with np.errstate(invalid="ignore"):
        mask = np.isfinite(depth_m) & (depth_m < nearest_empty - DIFFERENCE_M)
    mask = ndimage.binary_opening(mask, iterations=1)
    labels, count = ndimage.label(mask)
    if count == 0:
        return mask
    sizes = np.bincount(labels.ravel())
    keep = sizes >= MIN_COMPONENT_PX
    keep[0] = False
    return keep[labels]


def _object_mask(depth_m: np.ndarray, empty_m: np.ndarray,
                 intrinsics: CameraIntrinsics) -> np.ndarray:
    return difference_mask(depth_m, empty_m) & container_interior(depth_m, empty_m, intrinsics)


def gqcnn_frames(root: Path) -> list[RealFrame]:
    folder = root / "gqcnn_primesense"
    intr = json.loads((folder / "primesense.intr").read_text())
    intrinsics = CameraIntrinsics(fx=intr["_fx"], fy=intr["_fy"], cx=intr["_cx"],
                                  cy=intr["_cy"], skew=intr.get("_skew", 0.0),
                                  width=int(intr["_width"]), height=int(intr["_height"]))
    lines = (folder / "primesense.tf").read_text().split("\n")
    t = np.array(lines[2].split(), np.float64)
    R = np.array([row.split() for row in lines[3:6]], np.float64)
    frames = []
    for n in GQCNN_FRAMES:
        depth = _nan_zero(np.load(folder / f"depth_{n}.npy")[..., 0])
        mask = np.asarray(Image.open(folder / f"segmask_{n}.png").convert("L")) > 0
        frames.append(RealFrame(f"gqcnn_primesense/{n}", depth, intrinsics, rigid(R, t),
                                mask, "calibrated", "given"))
    return frames


def _cam_info_matrices(text: str) -> dict[str, np.ndarray]:
    """``# title`` -> the matrix of numbers below it, from an APC ``cam.info.txt``."""
    out: dict[str, np.ndarray] = {}
    title: str | None = None
    rows: list[list[float]] = []
    for line in [*text.splitlines(), "#"]:
        if line.startswith("#"):
            if title is not None and rows:
                out[title] = np.array(rows, np.float64)
            title, rows = line.lstrip("# ").strip(), []
        elif line.strip():
            rows.append([float(v) for v in line.split()])
    return out


def apc_frames(root: Path) -> list[RealFrame]:
    folder = root / "apc_shelf"
    matrices = _cam_info_matrices((folder / "cam.info.txt").read_text())
    K = matrices["Color camera intrinsic matrix"]
    frames = []
    for n in APC_FRAMES:
        stem = f"frame-{n:06d}"
        depth = read_deci_mm_png(folder / f"{stem}.depth.png", APC_BIT_ROTATION)
        height, width = depth.shape
        mask = np.asarray(Image.open(folder / "segm" / f"{stem}.segm.png")) > 0
        pose = matrices[f"Camera-to-world extrinsic matrix (camera pose) for {stem}"]
        frames.append(RealFrame(f"apc_shelf/{n}", depth,
                                CameraIntrinsics.from_matrix(K, width, height), pose,
                                mask, "calibrated", "given"))
    return frames


def arc_frames(root: Path) -> list[RealFrame]:
    folder = root / "arc_robot_vision"
    frames = []
    demo = folder / "suction_demo"
    depth = read_deci_mm_png(demo / "test-image.depth.png")
    empty = read_deci_mm_png(demo / "test-background.depth.png")
    height, width = depth.shape
    intrinsics = CameraIntrinsics.from_matrix(np.loadtxt(demo / "test-camera-intrinsics.txt"),
                                              width, height)
    frames.append(RealFrame("arc_suction_demo/test-image", depth,
                            intrinsics, np.eye(4), _object_mask(depth, empty, intrinsics),
                            "identity", "background difference"))
    jaw = folder / "parallel_jaw_demo"
    for n in PARALLEL_JAW_CAMERAS:
        depth = read_deci_mm_png(jaw / f"input-{n}.depth.png")
        empty = read_deci_mm_png(jaw / f"background-{n}.depth.png")
        height, width = depth.shape
        intrinsics = CameraIntrinsics.from_matrix(
            np.loadtxt(jaw / f"camera-{n}.intrinsics.txt"), width, height)
        frames.append(RealFrame(f"arc_parallel_jaw/input-{n}", depth, intrinsics,
                                np.loadtxt(jaw / f"camera-{n}.pose.txt"),
                                _object_mask(depth, empty, intrinsics), "calibrated",
                                "background difference"))
    return frames


def load_real_frames(root: Path = DEFAULT_DEPTH_DIR) -> list[RealFrame]:
    """Every frame of the sources present under ``root`` (missing sources are skipped)."""
    root = Path(root)
    frames: list[RealFrame] = []
    for folder, loader in (("gqcnn_primesense", gqcnn_frames), ("apc_shelf", apc_frames),
                           ("arc_robot_vision", arc_frames)):
        if (root / folder).is_dir():
            frames.extend(loader(root))
    return frames


def mask_hits(mask: np.ndarray, pixels_uv: np.ndarray) -> np.ndarray:
    """(K,) bool: each pixel (K, 2) [u, v] lies inside ``mask`` (outside the image or
    NaN: False); the service's own test (``geometry.camera.pixels_in_mask``)."""
    return pixels_in_mask(mask, pixels_uv)


_FRAME_SOURCE = re.compile(r"^[^/]+")


def frame_source(name: str) -> str:
    """The source folder part of a frame name ("gqcnn_primesense/5" -> "gqcnn_primesense")."""
    found = _FRAME_SOURCE.match(name)
    return found.group(0) if found else name


def frame_records(frame: RealFrame, predictors: dict) -> list[dict]:
    """One record per policy: where the answer's top grasps land against the mask."""
    from model_export.transfer.serving import ask

    out = []
    for policy, predictor in predictors.items():
        answer = ask(predictor, policy, frame.depth_m, frame.intrinsics, frame.T_base_cam)
        hits = mask_hits(frame.object_mask, answer.pixels_uv)
        out.append({
            "frame": frame.name,
            "source": frame_source(frame.name),
            "policy": policy,
            "extrinsics": frame.extrinsics,
            "mask_source": frame.mask_source,
            "num_grasps": len(answer.scores),
            "scores": answer.scores.tolist(),
            "pixels_uv": answer.pixels_uv.tolist(),
            "on_object": hits.tolist(),
            "top5_off_object": int((~hits).sum()),
            "warnings": list(answer.warnings),
        })
    return out
