"""Per-point graspability head (METHOD.md §3, thesis 6.1.2)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from model_export.config import ClassifierConfig
from model_export.nets.pointnet2 import SharedMLP

#: Graspable / not graspable.
NUM_CLASSES = 2
#: Index of the "graspable" class in the logits.
POSITIVE_CLASS = 1


class PointClassifier(nn.Module):
    """Three 1x1 convolutions: conv-BN-ReLU per hidden width, then a conv to 2 logits.

    forward(features (..., C)) -> logits (..., 2) float32. Works on any leading shape,
    so it scores all N points (B, N, C) or the M sampled ones (B, M, C) alike.
    """

    def __init__(self, in_channels: int, cfg: ClassifierConfig) -> None:
        super().__init__()
        self.hidden = SharedMLP(in_channels, cfg.hidden_widths)
        self.out = nn.Linear(self.hidden.out_channels, NUM_CLASSES)

    def forward(self, features: Tensor) -> Tensor:
        return self.out(self.hidden(features))


def positive_probability(logits: Tensor) -> Tensor:
    """(..., 2) logits -> (..., ) probability of the graspable class, in [0, 1]."""
    return torch.softmax(logits, dim=-1)[..., POSITIVE_CLASS]
