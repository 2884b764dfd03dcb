"""Fixtures of the inference tests: a small GraspNet, trained a few steps, exported.

This bundle is a test fixture (seconds of training on random clouds), never the
bundled default model.
"""

from __future__ import annotations

import pytest

SMALL_POINTS = 256
SMALL_SAMPLES = 16
TRAIN_STEPS = 8
TRAIN_BATCH = 2
TRAIN_LR = 3e-3
TRAIN_SEED = 3
#: Upward-facing normals (within this angle of +z) are the fixture's positives.
UP_CONE_DEG = 30.0


def small_config():
    from model_export.config import (
        BackboneConfig,
        SelectionSamplerConfig,
        SetAbstractionConfig,
        TrainConfig,
    )

    return TrainConfig(
        name="inference-test-net",
        backbone=BackboneConfig(
            num_points=SMALL_POINTS,
            stem_widths=(16,),
            levels=(
                SetAbstractionConfig(num_centroids=64, radii_m=(0.03, 0.06), num_samples=(8, 16),
                                     mlp_widths=(16, 32)),
                SetAbstractionConfig(num_centroids=16, radii_m=(0.06, 0.12), num_samples=(8, 16),
                                     mlp_widths=(32, 64)),
            ),
            fp_widths=((64,), (32,)),
        ),
        selection=SelectionSamplerConfig(num_samples=SMALL_SAMPLES, local_widths=(32,),
                                         head_widths=(32,)),
        steps=TRAIN_STEPS,
    )


def train_small_net(cfg):
    """A few Adam steps of BCE on "the normal points up" over random clouds."""
    import math

    import torch

    from model_export.nets.grasp_net import GraspNet

    torch.manual_seed(TRAIN_SEED)
    generator = torch.Generator().manual_seed(TRAIN_SEED)
    net = GraspNet.from_config(cfg)
    optimiser = torch.optim.Adam(net.parameters(), lr=TRAIN_LR)
    net.train()
    for _ in range(TRAIN_STEPS):
        points = torch.rand((TRAIN_BATCH, SMALL_POINTS, 3), generator=generator) * 0.3
        normals = torch.nn.functional.normalize(
            torch.randn((TRAIN_BATCH, SMALL_POINTS, 3), generator=generator), dim=-1)
        labels = (normals[..., 2] > math.cos(math.radians(UP_CONE_DEG))).float()
        scores, _, _ = net(points, normals)
        loss = torch.nn.functional.binary_cross_entropy(scores.clamp(1e-6, 1 - 1e-6), labels)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return net.eval()


@pytest.fixture(scope="session")
def bundle_dir(tmp_path_factory):
    """Directory of a verified bundle of the small trained GraspNet."""
    import warnings

    from model_export.export import ExportInputs, export_model
    from service.geometry.preprocess import PreprocessParams

    cfg = small_config()
    net = train_small_net(cfg)
    out = tmp_path_factory.mktemp("bundle") / "small"
    info = ExportInputs(
        num_points=SMALL_POINTS,
        preprocess=PreprocessParams(num_points=SMALL_POINTS, voxel_size_m=0.006).to_dict(),
        cup_radius_m=0.01,
        positive_threshold=0.5,
        training_config=cfg.to_dict(),
        name="inference-test-net",
        version="0.0.1-test",
        training={"steps": TRAIN_STEPS},
    )
    with warnings.catch_warnings():
        # torch's dynamo exporter pickles pytree specs through a deprecated isinstance check.
        warnings.filterwarnings("ignore", r"`isinstance\(treespec, LeafSpec\)`", FutureWarning)
        export_model(net, out, info)
    return out
