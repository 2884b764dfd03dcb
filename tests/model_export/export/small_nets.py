"""A tiny network with GraspNet's I/O contract, trained for a few steps: a test fixture.

``forward(points (B, N, 3), normals (B, N, 3)) -> (point_scores (B, N) in [0, 1],
sample_indices (B, M) int64, sample_scores (B, M))``, centring inside the graph, as
``model_export.nets.grasp_net.GraspNet`` does. It learns that upward-facing surfaces
are graspable, which is enough to make its scores vary from point to point (so that
the top-M selection is not a tie) and to give a golden scene a stable best point.
It is NOT a grasp model and is never bundled.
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
        normals = nn.functional.normalize(torch.randn((4, num_points, 3), generator=generator), dim=-1)
        labels = (normals[..., 2] > np.cos(np.deg2rad(30.0))).float()
        scores, _, _ = net(points, normals)
        loss = nn.functional.binary_cross_entropy(scores, labels)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return net.eval()
