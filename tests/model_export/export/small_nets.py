"""Small networks trained for a few steps inside the tests: fixtures, never bundled.

``TinyGraspNet`` is a per-point MLP with GraspNet's I/O contract (fast to export, for
the exporter's own tests); ``small_config`` / ``train_small_net`` build the real
``GraspNet`` at a few hundred points for the tests that need the real graph.

Both follow ``forward(points (B, N, 3), normals (B, N, 3)) -> (point_scores (B, N) in [0, 1],
sample_indices (B, M) int64, sample_scores (B, M))``, centring inside the graph, as
``model_export.nets.grasp_net.GraspNet`` does. Both learn that upward-facing surfaces
are graspable, which is enough to make its scores vary from point to point (so that
the top-M selection is not a tie) and to give a golden scene a stable best point.
Neither is a grasp model.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

TINY_HIDDEN = 16
TINY_TRAIN_STEPS = 40
TINY_LR = 0.02
TINY_SEED = 7


class TinyGraspNet(nn.Module):
    def __init__(self, num_samples: int) -> None:
        super().__init__()
        self.num_samples = num_samples
        self.mlp = nn.Sequential(nn.Linear(6, TINY_HIDDEN), nn.ReLU(), nn.Linear(TINY_HIDDEN, 1))

    def forward(self, points: torch.Tensor, normals: torch.Tensor):
        centred = points - points.mean(dim=1, keepdim=True)
        logits = self.mlp(torch.cat([centred, normals], dim=-1)).squeeze(-1)
        scores = torch.sigmoid(logits)
        sample_scores, sample_indices = torch.topk(scores, self.num_samples, dim=1)
        return scores, sample_indices, sample_scores


def train_tiny_net(num_points: int, num_samples: int) -> TinyGraspNet:
    """A few Adam steps on random clouds whose label is "the normal points up"."""
    generator = torch.Generator().manual_seed(TINY_SEED)
    torch.manual_seed(TINY_SEED)
    net = TinyGraspNet(num_samples)
    optimiser = torch.optim.Adam(net.parameters(), lr=TINY_LR)
    for _ in range(TINY_TRAIN_STEPS):
        points = torch.rand((4, num_points, 3), generator=generator) * 0.3
        normals = nn.functional.normalize(
            torch.randn((4, num_points, 3), generator=generator), dim=-1)
        labels = (normals[..., 2] > np.cos(np.deg2rad(30.0))).float()
        scores, _, _ = net(points, normals)
        loss = nn.functional.binary_cross_entropy(scores, labels)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return net.eval()


SMALL_POINTS = 256
SMALL_SAMPLES = 16
TRAIN_STEPS = 8
TRAIN_BATCH = 2
TRAIN_LR = 3e-3
TRAIN_SEED = 3
#: Upward-facing normals (within this angle of +z) are the fixture's positives.
UP_CONE_DEG = 30.0


def small_config():
    """A GraspNet config of a few thousand parameters at ``SMALL_POINTS`` points."""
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


