"""Fixtures of the export tests: a tiny trained network and the manifest facts around it."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

from model_export.export import ExportInputs

TINY_POINTS = 256
TINY_SAMPLES = 16


def load_small_nets():
    """Import ``small_nets.py`` beside this file (tests are not a package in importlib mode)."""
    name = "_suction_grasp_tests_small_nets"
    if name not in sys.modules:
        path = Path(__file__).with_name("small_nets.py")
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


@pytest.fixture(scope="session")
def tiny_net():
    return load_small_nets().train_tiny_net(TINY_POINTS, TINY_SAMPLES)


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


@pytest.fixture(scope="session")
def small_checkpoint(tmp_path_factory):
    """A checkpoint of the small real GraspNet in the trainer's layout, plus an evaluation."""
    import json

    import torch

    nets = load_small_nets()
    cfg = nets.small_config()
    net = nets.train_small_net(cfg)
    run_dir = tmp_path_factory.mktemp("run")
    path = run_dir / "checkpoint.pt"
    torch.save({"config": cfg.to_dict(), "model": {f"net.{k}": v for k, v in
                                                    net.state_dict().items()},
                "step": nets.TRAIN_STEPS, "wall_time_s": 1.5, "quality_threshold": 0.5,
                "cup_radius_m": 0.012}, path)
    # The layout model_export.evaluate writes beside a checkpoint (plus a baseline row).
    (run_dir / "evaluation.json").write_text(json.dumps({
        "split": "test", "checkpoint": path.name,
        "rows": {f"{cfg.name}/classifier": {"f1": 0.42, "top1_cm": 2.5},
                 f"{cfg.name}/sampler": {"coverage": 0.6},
                 "other-run/classifier": {"f1": 0.99},
                 "analytic": {"f1": 0.30, "top1_cm": 3.1}},
    }))
    return path
