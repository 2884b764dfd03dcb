"""Shared helpers for the data-engine tests: tiny cameras, hand-made scenes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from model_export.objects.asset import ObjectAsset, asset_from_parts
from model_export.objects.meshes import DEFAULT_MESH_DIR
from model_export.scenes.cameras import SENSOR_PRESETS, look_at_camera
from model_export.scenes.scene import Scene, compose_scene

#: Small images keep every test fast.
TEST_WIDTH, TEST_HEIGHT = 160, 120
#: Where hand-made scenes sit in the base frame.
SCENE_XY = np.array([0.5, 0.0])


def pose_at(z: float, R: np.ndarray | None = None, xy: np.ndarray = SCENE_XY) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = [xy[0], xy[1], z]
    return T


def overhead_scene(objects: list[tuple[ObjectAsset, np.ndarray]], height_m: float = 0.6) -> Scene:
    """Objects on a table at z = 0 seen straight down from ``height_m``."""
    preset = SENSOR_PRESETS[0].scaled(TEST_WIDTH, TEST_HEIGHT)
    cam = look_at_camera(
        np.array([SCENE_XY[0], SCENE_XY[1], height_m]), np.array([*SCENE_XY, 0.0]), 0.0
    )
    return compose_scene(objects, preset.intrinsics(), cam, preset=preset)


def box_asset(extents) -> ObjectAsset:
    return asset_from_parts("box-test", "box", [trimesh.creation.box(extents=extents)])


@pytest.fixture(scope="session")
def mesh_dir() -> Path:
    if not DEFAULT_MESH_DIR.is_dir():
        pytest.skip(f"shared meshes not found at {DEFAULT_MESH_DIR} (../shared/data/meshes)")
    return DEFAULT_MESH_DIR
