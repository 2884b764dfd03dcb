"""Shared data folders of the transfer tests (skipped where ../shared/data is absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

from model_export.objects.meshes import DEFAULT_MESH_DIR
from model_export.transfer.real_frames import DEFAULT_DEPTH_DIR


@pytest.fixture(scope="session")
def mesh_dir() -> Path:
    if not DEFAULT_MESH_DIR.is_dir():
        pytest.skip(f"shared meshes not found at {DEFAULT_MESH_DIR} (../shared/data/meshes)")
    return DEFAULT_MESH_DIR


@pytest.fixture(scope="session")
def depth_dir() -> Path:
    if not DEFAULT_DEPTH_DIR.is_dir():
        pytest.skip(f"real frames not found at {DEFAULT_DEPTH_DIR} (../shared/data/depth)")
    return DEFAULT_DEPTH_DIR
