"""Fixtures of the export tests: a tiny trained network and the manifest facts around it."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

from model_export.export import ExportInputs

TINY_POINTS = 256
TINY_SAMPLES = 16


def load_tiny_net_module():
    """Import ``tiny_net.py`` beside this file (tests are not a package in importlib mode)."""
    name = "_suction_grasp_tests_tiny_net"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name("tiny_net.py"))
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


@pytest.fixture(scope="session")
def tiny_net():
    return load_tiny_net_module().train_tiny_net(TINY_POINTS, TINY_SAMPLES)


@pytest.fixture
def tiny_info() -> ExportInputs:
    return ExportInputs(
        num_points=TINY_POINTS,
        preprocess={"voxel_size_m": 0.004, "num_points": TINY_POINTS},
        cup_radius_m=0.01,
        positive_threshold=0.5,
        training_config={"name": "tiny", "steps": 40},
        name="tiny-test-net",
        metrics={"val.f1": 0.5},
    )
