"""Real RealSense frames of a cluttered ARC tote (``../shared/data/depth/arc_robot_vision``).

The suction demo has a frame of the tote with objects and one of the empty tote from
the same camera; a pixel is "on an object" where its depth differs from the empty
tote's by more than 1 cm (compared with the nearest background readings within
2 px, so that 1 px of registration noise is not an object). No extrinsics are given,
so the service answers in the camera frame.

The bin ROI is what an integrator calibrates once from the empty tote: the region of
its floor (the empty frame's dominant plane), passed as ``mask``. It excludes the
tote's walls and rim and the neighbouring tote, not any object: a grasp on the floor
inside it would fail the on-object check.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from service.geometry.camera import CameraIntrinsics, backproject
from service.geometry.plane import dominant_plane
from service.inference.manifest import load_bundle
from service.models import bundled_model_dir
from service.policies.analytic import AnalyticPolicy
from service.policies.learned import LearnedPolicy
from service.predictor import Predictor
from service.types import PredictParams

logger = logging.getLogger(__name__)

pytestmark = pytest.mark.realdata

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "depth" / "arc_robot_vision"
SUCTION_DEMO = DATA / "suction_demo"
#: Depth PNGs are in deci-millimetres (SOURCE.md).
DEPTH_SCALE_M = 1e-4
ON_OBJECT_M = 0.01
BACKGROUND_WINDOW_PX = 2
TOP_K = 5


def load_depth(path: Path) -> np.ndarray:
    raw = np.asarray(Image.open(path))
    assert raw.dtype == np.uint16, f"{path.name} is not a 16-bit depth PNG"
    depth = raw.astype(np.float32) * DEPTH_SCALE_M
    depth[raw == 0] = np.nan
    return depth


@pytest.fixture(scope="module")
def suction_demo() -> tuple[np.ndarray, np.ndarray, CameraIntrinsics]:
    if not SUCTION_DEMO.is_dir():
        pytest.skip(f"real frames not found at {SUCTION_DEMO} (needs ../shared beside the repo)")
    depth = load_depth(SUCTION_DEMO / "test-image.depth.png")
    background = load_depth(SUCTION_DEMO / "test-background.depth.png")
    K = np.loadtxt(SUCTION_DEMO / "test-camera-intrinsics.txt")
    height, width = depth.shape
    return depth, background, CameraIntrinsics.from_matrix(K, width, height)


def on_object(depth: np.ndarray, background: np.ndarray, uv: np.ndarray) -> bool:
    u, v = np.rint(uv).astype(int)
    r = BACKGROUND_WINDOW_PX
    window = background[max(v - r, 0) : v + r + 1, max(u - r, 0) : u + r + 1]
    window = window[np.isfinite(window)]
    if not np.isfinite(depth[v, u]) or window.size == 0:
        return False
    return bool(np.min(np.abs(window - depth[v, u])) > ON_OBJECT_M)


def bin_floor_roi(background: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """(H, W) bool: the empty tote's floor region (its dominant plane, holes filled)."""
    points, pixels = backproject(background, intrinsics)
    plane = dominant_plane(points, 0.01, np.random.default_rng(0))
    assert plane is not None
    floor = np.zeros(background.shape, dtype=bool)
    uv = pixels[plane.inliers].astype(int)
    floor[uv[:, 1], uv[:, 0]] = True
    floor = ndimage.binary_opening(floor, iterations=2)
    labels, _ = ndimage.label(floor)
    floor = labels == np.argmax(np.bincount(labels.ravel())[1:]) + 1
    return ndimage.binary_fill_holes(ndimage.binary_closing(floor, iterations=5))


def report(name: str, hits: list[bool]) -> str:
    line = f"{name}: top-1 on object: {hits[:1]}, top-{TOP_K} on-object rate {np.mean(hits):.2f}"
    logger.info(line)
    print(line)
    return line


def _policy(name: str):
    if name == "analytic":
        return AnalyticPolicy()
    return LearnedPolicy(load_bundle(bundled_model_dir()))


@pytest.mark.parametrize("policy", ["analytic", "learned"])
def test_top_grasp_in_the_bin_lands_on_an_object(suction_demo, policy) -> None:
    # The learned policy is the bundled model, trained on synthetic scenes only.
    depth, background, intrinsics = suction_demo
    roi = bin_floor_roi(background, intrinsics)
    assert 0.2 < roi.mean() < 0.6
    predictor = Predictor({policy: _policy(policy)}, policy)
    out = predictor.predict(depth, intrinsics, np.eye(4), PredictParams(top_k=TOP_K, mask=roi))
    assert out.frame == "camera" and len(out.grasps) == TOP_K
    hits = [on_object(depth, background, g.pixel_uv) for g in out.grasps]
    report(f"suction_demo, bin ROI, {policy}", hits)
    assert hits[0], f"top grasp at pixel {out.grasps[0].pixel_uv} is not on an object"
    assert np.mean(hits) >= 0.6


def test_whole_frame_rates_are_reported(suction_demo) -> None:
    """Without an ROI the tote's rim and the neighbouring tote compete with the
    objects; this records the rate (no threshold beyond the answer being sane)."""
    depth, background, intrinsics = suction_demo
    predictor = Predictor({"analytic": AnalyticPolicy()}, "analytic")
    out = predictor.predict(depth, intrinsics, np.eye(4), PredictParams(top_k=TOP_K))
    assert len(out.grasps) == TOP_K
    assert all(0.0 < g.score <= 1.0 for g in out.grasps)
    report("suction_demo, whole frame", [on_object(depth, background, g.pixel_uv)
                                         for g in out.grasps])


@pytest.mark.parametrize("policy", ["analytic", "learned"])
def test_refined_grasps_stand_above_the_roi_floor_in_the_tote(policy) -> None:
    """On the calibrated parallel-jaw frame the learned top grasp once slid 7 mm above
    the tote's floor beside the whisk, onto a pixel only the whisk's rim cell labelled:
    every returned grasp must stand above the region of interest's floor."""
    folder = DATA / "parallel_jaw_demo"
    if not folder.is_dir():
        pytest.skip(f"real frames not found at {folder} (needs ../shared beside the repo)")
    depth = load_depth(folder / "input-0.depth.png")
    height, width = depth.shape
    intrinsics = CameraIntrinsics.from_matrix(np.loadtxt(folder / "camera-0.intrinsics.txt"),
                                              width, height)
    T_base_cam = np.loadtxt(folder / "camera-0.pose.txt")
    out = Predictor({policy: _policy(policy)}, policy).predict(
        depth, intrinsics, T_base_cam, PredictParams(top_k=TOP_K))
    scene = out.scene
    assert scene is not None and scene.support is not None
    assert scene.roi_min_height_m is not None and len(out.grasps) > 0
    R, t = T_base_cam[:3, :3], T_base_cam[:3, 3]
    contacts_cam = (np.array([g.position_m for g in out.grasps]) - t) @ R
    heights = scene.support.signed_distance(contacts_cam)
    assert np.all(heights > scene.roi_min_height_m), heights
