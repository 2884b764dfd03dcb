"""Learned samplers (METHOD.md §4, thesis ch. 4 and 6.2): each takes the backbone's
per-point features and picks M of the N input points for the classifier to score.

Both return their choice as *weights over input points*, so one helper,
``soft_gather``, turns it into sampled coordinates, features or labels in training
(differentiable) and the same call reproduces a hard gather at inference.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from model_export.config import ChamferSamplerConfig, SelectionSamplerConfig
from model_export.nets.pointnet2 import SharedMLP, gather_points, knn

#: Logit given to already-picked points in greedy unique decoding (finite, so no inf
#: reaches the ONNX graph).
TAKEN_LOGIT = -1e9
#: Floor on the squared projection temperature t^2, so the softmax never divides by 0.
MIN_PROJECTION_T2 = 1e-4
#: The generator's last layer starts this small, so generated points start near the
#: centre of the (centred) cloud rather than metres away from it.
GENERATOR_OUTPUT_INIT_SCALE = 0.01


def soft_gather(values: Tensor, weights: Tensor, index: Tensor) -> Tensor:
    """Weighted sum of gathered rows: out[b, m] = sum_k weights[b, m, k] values[b, index[b, m, k]].

    Args:
        values: (B, N, C).
        weights: (B, M, K).
        index: (B, M, K) int64 into N.

    Returns:
        (B, M, C).
    """
    return (gather_points(values, index) * weights.unsqueeze(-1)).sum(dim=2)


class SelectionSampler(nn.Module):
    """LSNet's selection matrix: per-point MLP, max-pooled global feature concatenated
    to every point, two more MLPs, sigmoid -> S_hat (B, M, N).

    Training (eq. 4.15-4.17): S = softmax((S_hat + U(0, gamma)) / tau) over the N points
    of each of the M rows; the caller draws the noise with its own generator.
    Inference (eq. 4.14): S = one_hot(argmax S_hat); taken on the pre-sigmoid logits,
    which order points the same way and never tie where the sigmoid saturates.
    """

    def __init__(self, in_channels: int, cfg: SelectionSamplerConfig) -> None:
        super().__init__()
        self.num_samples = cfg.num_samples
        self.temperature = cfg.temperature
        self.unique_at_inference = cfg.unique_at_inference
        self.local = SharedMLP(in_channels, cfg.local_widths)
        self.head = SharedMLP(2 * self.local.out_channels, cfg.head_widths)
        self.out = nn.Linear(self.head.out_channels, cfg.num_samples)

    def logits(self, features: Tensor) -> Tensor:
        """(B, N, C) -> pre-sigmoid selection logits (B, M, N)."""
        local = self.local(features)
        global_feature = local.amax(dim=1, keepdim=True).expand_as(local)
        return self.out(self.head(torch.cat([local, global_feature], dim=-1))).transpose(1, 2)

    def indices(self, features: Tensor) -> Tensor:
        """Inference: (B, N, C) -> (B, M) int64, the argmax of every row (or the greedy
        distinct decoding when ``unique_at_inference``)."""
        logits = self.logits(features)
        return unique_argmax(logits) if self.unique_at_inference else logits.argmax(dim=-1)

    def forward(self, features: Tensor, noise: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """(B, N, C), optional noise (B, M, N) -> selection (B, M, N), indices (B, M).

        In training the selection rows are softmax distributions; in eval they are
        one-hot. ``indices`` is the argmax of each row either way.
        """
        logits = self.logits(features)
        if not self.training:
            idx = logits.argmax(dim=-1)
            hard = torch.zeros_like(logits).scatter_(-1, idx.unsqueeze(-1), 1.0)
            return hard, idx
        s_hat = torch.sigmoid(logits)
        if noise is not None:
            s_hat = s_hat + noise
        selection = torch.softmax(s_hat / self.temperature, dim=-1)
        return selection, selection.argmax(dim=-1)

    @staticmethod
    def as_gather(selection: Tensor) -> tuple[Tensor, Tensor]:
        """Dense selection (B, M, N) -> (weights (B, M, N), index (B, M, N)) for ``soft_gather``."""
        batch, rows, n = selection.shape
        index = torch.arange(n, device=selection.device).expand(batch, rows, n)
        return selection, index


def unique_argmax(logits: Tensor) -> Tensor:
    """Greedy distinct decoding of a selection matrix: row m takes its best point among
    those rows 0..m-1 did not take. (B, M, N) -> (B, M) int64, distinct per scene when
    M <= N. M is static, so the loop unrolls into M small steps in an exported graph."""
    batch, rows, n = logits.shape
    taken = torch.zeros(batch, n, dtype=torch.bool, device=logits.device)
    picks = []
    for m in range(rows):
        idx = logits[:, m].masked_fill(taken, TAKEN_LOGIT).argmax(dim=-1, keepdim=True)
        taken = taken.scatter(1, idx, True)
        picks.append(idx)
    return torch.cat(picks, dim=1)


def relaxation_bound(step: int, base: float, decay_steps: int) -> float:
    """gamma = r ** (step / decay_step) (eq. 4.17), the upper bound of the relaxation noise."""
    return float(base ** (step / decay_steps))


class ChamferSampler(nn.Module):
    """SampleNet-style generator: per-point MLP, max pool, 4 fully connected layers (the
    hidden ones with BN + ReLU) -> M generated points in the centred cloud's frame.

    Training: each generated point is softly projected onto its k nearest input points,
    weights softmax(-d^2 / (ell^2 t^2)) with t learnable (eq. 4.4-4.5; ell is a fixed
    length unit so t starts near 1). Inference: each point snaps to its nearest input
    point (4.1.1), so duplicates can occur.
    """

    def __init__(self, in_channels: int, cfg: ChamferSamplerConfig) -> None:
        super().__init__()
        self.num_samples = cfg.num_samples
        self.k = cfg.projection_k
        self.length_m = cfg.projection_length_m
        self.local = SharedMLP(in_channels, cfg.local_widths)
        self.fc = SharedMLP(self.local.out_channels, cfg.fc_widths)
        self.out = nn.Linear(self.fc.out_channels, 3 * cfg.num_samples)
        with torch.no_grad():
            self.out.weight.mul_(GENERATOR_OUTPUT_INIT_SCALE)
            self.out.bias.zero_()
        self.temperature = nn.Parameter(torch.tensor(float(cfg.initial_temperature)))

    def temperature_squared(self) -> Tensor:
        """t^2, floored; also the projection loss (eq. 4.6)."""
        return (self.temperature * self.temperature).clamp_min(MIN_PROJECTION_T2)

    def generate(self, features: Tensor) -> Tensor:
        """(B, N, C) -> generated points (B, M, 3), centred-cloud frame, metres."""
        global_feature = self.local(features).amax(dim=1)
        return self.out(self.fc(global_feature)).reshape(-1, self.num_samples, 3)

    def indices(self, features: Tensor, xyz: Tensor) -> Tensor:
        """Inference: nearest input point of every generated point, (B, M) int64."""
        _, idx = knn(self.generate(features).detach(), xyz, 1)
        return idx[..., 0]

    def forward(self, features: Tensor, xyz: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(B, N, C), centred xyz (B, N, 3) -> generated (B, M, 3), projection weights
        (B, M, k), neighbour indices (B, M, k); in eval k = 1 with weight 1 (snapping)."""
        generated = self.generate(features)
        if not self.training:
            _, idx = knn(generated.detach(), xyz, 1)
            return generated, torch.ones_like(idx, dtype=generated.dtype), idx
        sq, idx = knn(generated, xyz, self.k)
        scale = self.length_m * self.length_m
        weights = torch.softmax(-sq / (scale * self.temperature_squared()), dim=-1)
        return generated, weights, idx
