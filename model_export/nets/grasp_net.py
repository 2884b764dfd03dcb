"""The composite networks: ``GraspNet`` (the exported inference graph) and
``GraspTrainModule`` (the same networks plus the training-only outputs).

Export contract (the ONNX export and the service's learned policy rely on it):

    GraspNet.eval().forward(points (B, N, 3) float32, raw base-frame metres, in
                            farthest-point order; normals (B, N, 3) float32;
                            with backbone.context_features, context (B, N, 8) float32,
                            service.scene.context.object_context of the same points)
      -> point_scores  (B, N) float32 in [0, 1], P(graspable) of every point
         sample_indices (B, M) int64 into N, the sampler's picks (sampler "none":
                        the M best-scored points, best first)
         sample_scores (B, M) float32, the classifier's score of each pick
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from model_export.config import SamplerKind, TrainConfig
from model_export.nets.classifier import PointClassifier, positive_probability
from model_export.nets.pointnet2 import PointNet2Backbone, SharedMLP, centre_cloud, top_k
from model_export.nets.samplers import ChamferSampler, SelectionSampler, soft_gather
from model_export.nets.single_point import SinglePointScorer


class GraspNet(nn.Module):
    """Backbone + per-point classifier + optional learned sampler."""

    def __init__(self, cfg: TrainConfig) -> None:
        super().__init__()
        self.sampler_kind: SamplerKind = cfg.sampler
        self.num_samples = cfg.num_samples
        self.backbone = PointNet2Backbone(cfg.backbone)
        width = self.backbone.out_channels
        self.classifier = PointClassifier(width, cfg.classifier)
        self.sampler: SelectionSampler | ChamferSampler | None
        if cfg.sampler == "selection":
            self.sampler = SelectionSampler(width, cfg.selection)
        elif cfg.sampler == "chamfer":
            self.sampler = ChamferSampler(width, cfg.chamfer)
        else:
            self.sampler = None

    @classmethod
    def from_config(cls, cfg: TrainConfig) -> GraspNet:
        return cls(cfg)

    @property
    def uses_context(self) -> bool:
        """Whether the graph takes the object-context input (a third input)."""
        return self.backbone.use_context

    def forward(self, points: Tensor, normals: Tensor, context: Tensor | None = None
                ) -> tuple[Tensor, Tensor, Tensor]:
        features = self.backbone(points, normals, context)
        point_scores = positive_probability(self.classifier(features))
        if isinstance(self.sampler, SelectionSampler):
            sample_indices = self.sampler.indices(features)
        elif isinstance(self.sampler, ChamferSampler):
            sample_indices = self.sampler.indices(features, centre_cloud(points))
        else:
            sample_indices = top_k(point_scores, self.num_samples, largest=True)[1]
        # The classifier is per point, so scoring the sampled features (S . F with a
        # one-hot S) is the gather of the per-point scores.
        sample_scores = torch.gather(point_scores, 1, sample_indices)
        return point_scores, sample_indices, sample_scores


class TrainOutputs(NamedTuple):
    """Everything the losses need from one training forward pass. Sampler fields are
    None when the run has no sampler; ``single_point_logits`` is None without one."""

    xyz: Tensor  # (B, N, 3) centred cloud, metres
    logits: Tensor  # (B, N, 2)
    sample_weights: Tensor | None  # (B, M, N) selection, or (B, M, k) projection
    sample_index: Tensor | None  # None: dense weights over all N; else (B, M, k)
    sample_xyz: Tensor | None  # (B, M, 3) soft-sampled points, centred frame
    sample_logits: Tensor | None  # (B, M, 2) classifier on the soft-sampled features
    generated_xyz: Tensor | None  # (B, M, 3) Chamfer sampler's raw points
    projection_t2: Tensor | None  # () Chamfer sampler's t^2
    single_point_logits: Tensor | None  # (B, C)
    #: Predicted offset of each point to its object's centre of mass, in units of
    #: ``COM_OFFSET_UNIT_M`` (B, N, 3); None without the auxiliary head.
    com_offset: Tensor | None = None


def apply_sampling(values: Tensor, weights: Tensor, index: Tensor | None) -> Tensor:
    """Sample per-point values (B, N, C) with a sampler's weights -> (B, M, C)."""
    if index is None:
        return torch.bmm(weights, values)
    return soft_gather(values, weights, index)


#: Width of the hidden layer of the centre-of-mass head.
COM_HEAD_WIDTH = 64
#: The centre-of-mass head predicts offsets in this unit (metres), so its outputs are O(1).
COM_OFFSET_UNIT_M = 0.1


class CentreOfMassHead(nn.Module):
    """Training-only auxiliary head: per-point features (B, N, C) -> the offset (B, N, 3)
    from the point to its object's centre of mass, in units of ``COM_OFFSET_UNIT_M``.
    The wrench part of a label depends on where that centre lies; asking the shared
    features to say so is a denser signal than the labels alone."""

    def __init__(self, in_channels: int) -> None:
        super().__init__()
        self.hidden = SharedMLP(in_channels, [COM_HEAD_WIDTH])
        self.out = nn.Linear(COM_HEAD_WIDTH, 3)

    def forward(self, features: Tensor) -> Tensor:
        return self.out(self.hidden(features))


class GraspTrainModule(nn.Module):
    """``GraspNet`` plus the optional single-point scorer, with a training forward that
    returns ``TrainOutputs``. This is the module DDP wraps; ``net`` is what is exported."""

    def __init__(self, cfg: TrainConfig) -> None:
        super().__init__()
        self.net = GraspNet.from_config(cfg)
        self.single_point = (SinglePointScorer(cfg.single_point) if cfg.single_point.enabled
                             else None)
        self.com_head = (CentreOfMassHead(self.net.backbone.out_channels)
                         if cfg.loss.com_offset_weight > 0 else None)
        #: Parts of ``net`` kept fixed (``TrainConfig.freeze``).
        self.frozen: tuple[str, ...] = tuple(cfg.freeze)
        for part in self.frozen:
            getattr(self.net, part).requires_grad_(False)

    def train(self, mode: bool = True) -> GraspTrainModule:
        """As ``nn.Module.train``, but frozen parts stay in eval mode, so their batch-norm
        statistics stay those they were trained with."""
        super().train(mode)
        for part in self.frozen:
            getattr(self.net, part).eval()
        return self

    def forward(self, points: Tensor, normals: Tensor, selection_noise: Tensor | None = None,
                candidates: Tensor | None = None, context: Tensor | None = None
                ) -> TrainOutputs:
        """points, normals (B, N, 3); selection_noise (B, M, N) or None; candidates
        (B, C) int64 for the single-point scorer or None; context (B, N, 8) or None
        (required when the backbone takes it)."""
        net = self.net
        xyz = centre_cloud(points)
        with torch.set_grad_enabled(torch.is_grad_enabled() and "backbone" not in self.frozen):
            features = net.backbone(points, normals, context)
        logits = net.classifier(features)
        weights = index = sample_xyz = sample_logits = generated = t2 = None
        if isinstance(net.sampler, SelectionSampler):
            weights, _ = net.sampler(features, selection_noise)
        elif isinstance(net.sampler, ChamferSampler):
            generated, weights, index = net.sampler(features, xyz)
            t2 = net.sampler.temperature_squared()
        if weights is not None:
            sample_xyz = apply_sampling(xyz, weights, index)
            sample_logits = net.classifier(apply_sampling(features, weights, index))
        single = None
        if self.single_point is not None and candidates is not None:
            single = self.single_point(points, normals, candidates)
        com = self.com_head(features) if self.com_head is not None else None
        return TrainOutputs(xyz, logits, weights, index, sample_xyz, sample_logits, generated,
                            t2, single, com)
