"""Fixtures of the inference tests: a small GraspNet, trained a few steps, exported.

This bundle is a test fixture (seconds of training on random clouds), never the
bundled default model.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest


def _small_nets():
    """``tests/model_export/export/small_nets.py`` (tests are not a package in importlib mode)."""
    name = "_suction_grasp_tests_small_nets"
    if name not in sys.modules:
        path = Path(__file__).resolve().parents[2] / "model_export" / "export" / "small_nets.py"
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


@pytest.fixture(scope="session")
def bundle_dir(tmp_path_factory):
    """Directory of a verified bundle of the small trained GraspNet."""
    import warnings

    from model_export.export import ExportInputs, export_model
    from service.geometry.preprocess import PreprocessParams

    nets = _small_nets()
    cfg = nets.small_config()
    net = nets.train_small_net(cfg)
    out = tmp_path_factory.mktemp("bundle") / "small"
    info = ExportInputs(
        num_points=nets.SMALL_POINTS,
        preprocess=PreprocessParams(num_points=nets.SMALL_POINTS, voxel_size_m=0.006).to_dict(),
        cup_radius_m=0.01,
        positive_threshold=0.5,
        training_config=cfg.to_dict(),
        name="inference-test-net",
        version="0.0.1-test",
        training={"steps": nets.TRAIN_STEPS},
    )
    with warnings.catch_warnings():
        # torch's dynamo exporter pickles pytree specs through a deprecated isinstance check.
        warnings.filterwarnings("ignore", r"`isinstance\(treespec, LeafSpec\)`", FutureWarning)
        export_model(net, out, info)
    return out
