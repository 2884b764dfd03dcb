"""Single-point scorer (METHOD.md §5, thesis 6.1.1): how good is a suction at THIS point.

A PointNet over the candidate's local patch (its k nearest points within a radius),
each patch point carrying its position relative to the candidate (divided by the patch
radius), its normal, and a one-hot channel that marks the candidate and its
neighbourhood (the thesis's extension of GQ-CNN's centred grasp). Average pooling over
the patch, fully connected layers, one logit.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from model_export.config import SinglePointConfig
from model_export.nets.pointnet2 import SharedMLP, gather_points, knn

#: xyz relative to the candidate, normal, one-hot neighbourhood flag.
PATCH_CHANNELS = 7


class SinglePointScorer(nn.Module):
    """forward(points (B, N, 3) metres, normals (B, N, 3), candidates (B, C) int64 into N)
    -> logits (B, C) float32; sigmoid gives the probability that the suction succeeds."""

    def __init__(self, cfg: SinglePointConfig) -> None:
        super().__init__()
        self.patch_points = cfg.patch_points
        self.patch_radius_m = cfg.patch_radius_m
        self.neighbourhood_radius_m = cfg.neighbourhood_radius_m
        self.point_mlp = SharedMLP(PATCH_CHANNELS, cfg.point_widths)
        self.fc = SharedMLP(self.point_mlp.out_channels, cfg.fc_widths)
        self.out = nn.Linear(self.fc.out_channels, 1)

    def patch(self, points: Tensor, normals: Tensor, candidates: Tensor) -> tuple[Tensor, Tensor]:
        """Patch features (B, C, K, 7) and validity mask (B, C, K) of each candidate."""
        centre = gather_points(points, candidates)  # (B, C, 3)
        sq, idx = knn(centre.detach(), points.detach(), self.patch_points)  # (B, C, K)
        inside = sq <= self.patch_radius_m * self.patch_radius_m
        rel = (gather_points(points, idx) - centre.unsqueeze(2)) * (1.0 / self.patch_radius_m)
        marked = (sq <= self.neighbourhood_radius_m * self.neighbourhood_radius_m).to(points.dtype)
        features = torch.cat([rel, gather_points(normals, idx), marked.unsqueeze(-1)], dim=-1)
        return features, inside

    def forward(self, points: Tensor, normals: Tensor, candidates: Tensor) -> Tensor:
        features, inside = self.patch(points, normals, candidates)
        per_point = self.point_mlp(features)
        mask = inside.to(per_point.dtype).unsqueeze(-1)
        # The candidate is its own nearest point, so every patch has >= 1 valid point.
        pooled = (per_point * mask).sum(dim=2) / mask.sum(dim=2)
        return self.out(self.fc(pooled))[..., 0]
