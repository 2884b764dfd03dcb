"""Loss terms of the thesis's networks (METHOD.md §3-5, thesis eq. 4.2-4.6, 4.18, 6.4,
6.7, 6.9), each a plain function of tensors, and ``total_loss`` that weighs them.

The distance terms (the thesis's MSEs and the Chamfer distance) go through
``robust_sq``: rho(d) = sqrt(1 + (d / s)^2) - 1 with s = ``distance_scale_m``, which is
(d / s)^2 / 2 - an MSE in units of s - within s of the target and grows linearly beyond,
so the terms are O(1) next to the cross-entropies, a far-off point still gets a full
gradient, and one scene whose points are 20 cm off cannot swamp the batch.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.nn import functional

from model_export.config import LossConfig, TrainConfig
from model_export.nets.classifier import positive_probability
from model_export.nets.grasp_net import COM_OFFSET_UNIT_M, TrainOutputs, apply_sampling
from model_export.nets.pointnet2 import square_distance

#: Stand-in for "no such point" in masked minima, m^2 (far beyond any scene).
FAR_M2 = 1e6
#: Quality within this of a scene's best counts as "the best labelled point" (ties).
BEST_QUALITY_TOLERANCE = 1e-6


def robust_sq(sq_m2: Tensor, scale_m: float) -> Tensor:
    """rho of squared distances (m^2): sqrt(1 + d^2 / s^2) - 1, see the module docstring."""
    return torch.sqrt(1.0 + sq_m2 / (scale_m * scale_m)) - 1.0


def best_point_mask(quality: Tensor) -> Tensor:
    """(B, N) quality -> (B, N) bool, the scene's best labelled point(s)."""
    best = quality.amax(dim=1, keepdim=True)
    return (quality >= best - BEST_QUALITY_TOLERANCE) & (best > 0)


def classification_loss(logits: Tensor, labels: Tensor, positive_weight: float,
                        point_weight: Tensor | None = None) -> Tensor:
    """Cross-entropy (eq. 6.4) over every point; logits (B, N, 2), labels (B, N) bool.
    ``point_weight`` (B, N) scales each point's term (0 = no label) in the weighted mean
    cross-entropy already takes over the class weights; None is all ones."""
    weight = torch.tensor([1.0, positive_weight], dtype=logits.dtype, device=logits.device)
    targets = labels.reshape(-1).long()
    if point_weight is None:
        return functional.cross_entropy(logits.reshape(-1, 2), targets, weight=weight)
    per_point = functional.cross_entropy(logits.reshape(-1, 2), targets, reduction="none")
    w = weight[targets] * point_weight.reshape(-1).to(logits.dtype)
    return (per_point * w).sum() / w.sum().clamp_min(1e-6)


def quality_loss(logits: Tensor, quality: Tensor, point_weight: Tensor | None = None) -> Tensor:
    """Binary cross-entropy of the positive probability against the label quality as a
    soft target; logits (B, N, 2), quality (B, N) in [0, 1]. Every point's graded
    quality, not only which side of the threshold it falls, reaches the classifier.
    ``point_weight`` (B, N): a weighted mean (0 = no label); None is the plain mean."""
    margin = logits[..., 1] - logits[..., 0]
    if point_weight is None:
        return functional.binary_cross_entropy_with_logits(margin, quality.clamp(0.0, 1.0))
    per_point = functional.binary_cross_entropy_with_logits(margin, quality.clamp(0.0, 1.0),
                                                            reduction="none")
    w = point_weight.to(margin.dtype)
    return (per_point * w).sum() / w.sum().clamp_min(1e-6)


def masked_min_sq_distance(queries: Tensor, points: Tensor, mask: Tensor) -> Tensor:
    """Squared distance from each query to its nearest *masked-in* point.

    Args:
        queries: (B, M, 3); points: (B, N, 3); mask: (B, N) bool.

    Returns:
        (B, M); FAR_M2 where a scene's mask is empty.
    """
    sq = square_distance(queries, points)
    sq = sq.masked_fill(~mask.unsqueeze(1), FAR_M2)
    return sq.amin(dim=-1)


def top_m_loss(logits: Tensor, xyz: Tensor, best_mask: Tensor, m: int, scale_m: float) -> Tensor:
    """The top-M term (eq. 6.7): the M best-scored points against the best labelled point.

    The points' positions are inputs, not outputs, so the gradient reaches the network
    through the scores: each of the current top M pays its probability times its
    squared distance to the nearest best labelled point, which pushes far points out of
    the top of the ranking and lets near ones in. Scenes with no best point are skipped.

    Args:
        logits: (B, N, 2); xyz: (B, N, 3) metres; best_mask: (B, N) bool.

    Returns:
        () loss.
    """
    probability = positive_probability(logits)
    top_p, top_idx = torch.topk(probability, min(m, probability.shape[1]), dim=1)
    top_xyz = torch.gather(xyz, 1, top_idx.unsqueeze(-1).expand(-1, -1, 3))
    sq = robust_sq(masked_min_sq_distance(top_xyz, xyz, best_mask), scale_m)
    valid = best_mask.any(dim=1)
    if not bool(valid.any()):
        return logits.sum() * 0.0
    return (top_p * sq)[valid].mean()


def sampling_loss(selection: Tensor) -> Tensor:
    """The selection matrix's uniqueness loss (eq. 4.18), (B, M, N) -> ().

    Per column c_j = sum_i S[i, j], the term | |c_j - 0.5| - 0.5 | is 0 exactly when a
    point is picked 0 or 1 times and grows when it is picked twice or more. The thesis
    takes the last absolute value ("lastly the absolute value"); without it the term
    would be smallest at c_j = 0.5, rewarding half-picked points instead.
    """
    column = selection.sum(dim=1)
    return ((column - 0.5).abs() - 0.5).abs().mean()


def soft_label_ce(logits: Tensor, targets: Tensor, weight: Tensor | None = None) -> Tensor:
    """Binary cross-entropy of 2-class logits (..., 2) against soft targets (...) in [0, 1];
    with ``weight`` (...) a weighted mean (0 = no label)."""
    log_p = torch.log_softmax(logits, dim=-1)
    per_item = -(targets * log_p[..., 1] + (1.0 - targets) * log_p[..., 0])
    if weight is None:
        return per_item.mean()
    return (per_item * weight).sum() / weight.sum().clamp_min(1e-6)


def sample_to_label_mse(sample_xyz: Tensor, xyz: Tensor, positives: Tensor,
                        scale_m: float) -> Tensor:
    """MSE between the sampled points and the labelled grasp points (eq. 6.9): each
    sampled point against its nearest positive, averaged over scenes with positives."""
    valid = positives.any(dim=1)
    if not bool(valid.any()):
        return sample_xyz.sum() * 0.0
    sq = robust_sq(masked_min_sq_distance(sample_xyz, xyz, positives), scale_m)
    return sq[valid].mean()


def simplification_loss(generated: Tensor, reference: Tensor, mask: Tensor,
                        scale_m: float) -> Tensor:
    """Chamfer distance (eq. 4.2) plus the worst generated point's distance (eq. 4.3).

    Args:
        generated: (B, M, 3); reference: (B, N, 3); mask: (B, N) bool, which reference
            points count (scenes with none are skipped).
    """
    valid = mask.any(dim=1)
    if not bool(valid.any()):
        return generated.sum() * 0.0
    sq = square_distance(generated, reference)  # (B, M, N)
    gen_to_ref = robust_sq(sq.masked_fill(~mask.unsqueeze(1), FAR_M2).amin(dim=2), scale_m)
    per_scene = (_reference_to_nearest(sq, mask, scale_m) + gen_to_ref.mean(dim=1)
                 + gen_to_ref.amax(dim=1))
    return per_scene[valid].mean()


def _reference_to_nearest(sq: Tensor, mask: Tensor, scale_m: float) -> Tensor:
    """Mean over each scene's masked-in reference points of rho(distance to the nearest
    sample); sq (B, M, N) sample-to-reference squared distances, mask (B, N) -> (B,)."""
    ref_to_sample = robust_sq(sq.amin(dim=1), scale_m)  # (B, N)
    count = mask.sum(dim=1).clamp_min(1).to(sq.dtype)
    return (ref_to_sample * mask).sum(dim=1) / count


def sample_spread_loss(sample_xyz: Tensor, xyz: Tensor, positives: Tensor,
                       scale_m: float) -> Tensor:
    """The reverse of eq. 6.9: each labelled grasp point against its nearest sampled
    point, averaged over scenes with positives. Eq. 6.9 alone is smallest when every
    sample sits on the one easiest grasp point; this term is smallest when the samples
    reach every grasp region, which is what coverage and unique points measure."""
    valid = positives.any(dim=1)
    if not bool(valid.any()):
        return sample_xyz.sum() * 0.0
    sq = square_distance(sample_xyz, xyz)  # (B, M, N)
    return _reference_to_nearest(sq, positives, scale_m)[valid].mean()


def single_point_loss(logits: Tensor, labels: Tensor) -> Tensor:
    """Cross-entropy (eq. 6.4) of the single-point scorer; logits, labels (B, C)."""
    return functional.binary_cross_entropy_with_logits(logits, labels.to(logits.dtype))


def com_offset_loss(predicted: Tensor, target_m: Tensor, mask: Tensor) -> Tensor:
    """Smooth-L1 between the centre-of-mass head's offsets (B, N, 3, in units of
    ``COM_OFFSET_UNIT_M``) and the true ones (B, N, 3, metres), over the points where
    ``mask`` (B, N) is set; 0 where none is."""
    if not bool(mask.any()):
        return predicted.sum() * 0.0
    target = target_m / COM_OFFSET_UNIT_M
    per_point = functional.smooth_l1_loss(predicted, target, reduction="none", beta=0.1)
    return per_point.sum(-1)[mask].mean()


def total_loss(outputs: TrainOutputs, quality: Tensor, labels: Tensor, cfg: TrainConfig,
               candidate_labels: Tensor | None = None, com_offset: Tensor | None = None,
               com_mask: Tensor | None = None, point_weight: Tensor | None = None
               ) -> tuple[Tensor, dict[str, float]]:
    """Weighted sum of every term that applies to this run.

    Args:
        outputs: the training forward's outputs.
        quality: (B, N) float32 label quality in [0, 1].
        labels: (B, N) bool, quality >= the dataset's threshold.
        cfg: the run's config (which sampler, the weights).
        candidate_labels: (B, C) bool labels of the single-point candidates, or None.
        com_offset, com_mask: (B, N, 3) metres and (B, N) bool, each point's offset to its
            object's centre of mass and where it is known (``SceneBatch``), or None.
        point_weight: (B, N) weight of each point's label (``SceneBatch.weight``; 0 = no
            label, as on the untried points of a recorded frame) in the per-point terms
            (cross-entropy, quality, the sampled points' cross-entropy), or None.

    Returns:
        the loss and a dict of each term's value for logging.
    """
    w: LossConfig = cfg.loss
    xyz = outputs.xyz
    terms: dict[str, Tensor] = {}
    terms["ce"] = classification_loss(outputs.logits, labels, w.positive_class_weight,
                                      point_weight)
    loss = terms["ce"]
    if w.quality_weight > 0:
        terms["quality"] = quality_loss(outputs.logits, quality, point_weight)
        loss = loss + w.quality_weight * terms["quality"]
    if w.top_m_weight > 0:
        terms["top_m"] = top_m_loss(outputs.logits, xyz, best_point_mask(quality), w.top_m,
                                    w.distance_scale_m)
        loss = loss + w.top_m_weight * terms["top_m"]
    if outputs.sample_weights is not None:
        assert outputs.sample_logits is not None and outputs.sample_xyz is not None
        sample_labels = apply_sampling(labels.to(xyz.dtype).unsqueeze(-1), outputs.sample_weights,
                                       outputs.sample_index)[..., 0]
        sample_weight = None
        if point_weight is not None:
            # Which samples carry a label is bookkeeping, not something to learn.
            with torch.no_grad():
                sample_weight = apply_sampling(point_weight.to(xyz.dtype).unsqueeze(-1),
                                               outputs.sample_weights,
                                               outputs.sample_index)[..., 0]
        terms["sample_ce"] = soft_label_ce(outputs.sample_logits, sample_labels, sample_weight)
        terms["sample_mse"] = sample_to_label_mse(outputs.sample_xyz, xyz, labels,
                                                  w.distance_scale_m)
        loss = loss + w.sample_ce_weight * terms["sample_ce"]
        loss = loss + w.sample_mse_weight * terms["sample_mse"]
        if w.sample_spread_weight > 0:
            terms["sample_spread"] = sample_spread_loss(outputs.sample_xyz, xyz, labels,
                                                        w.distance_scale_m)
            loss = loss + w.sample_spread_weight * terms["sample_spread"]
        if outputs.sample_index is None:
            terms["sampling"] = sampling_loss(outputs.sample_weights)
            loss = loss + w.sampling_weight * terms["sampling"]
    if outputs.generated_xyz is not None:
        assert outputs.projection_t2 is not None
        positives_only = cfg.chamfer.chamfer_reference == "positives"
        reference = labels if positives_only else torch.ones_like(labels)
        terms["simplification"] = simplification_loss(outputs.generated_xyz, xyz, reference,
                                                      w.distance_scale_m)
        terms["projection"] = outputs.projection_t2
        loss = loss + w.simplification_weight * terms["simplification"]
        loss = loss + w.projection_weight * terms["projection"]
    if outputs.single_point_logits is not None and candidate_labels is not None:
        terms["single_point"] = single_point_loss(outputs.single_point_logits, candidate_labels)
        loss = loss + w.single_point_weight * terms["single_point"]
    if outputs.com_offset is not None:
        if com_offset is None or com_mask is None:
            raise ValueError("loss.com_offset_weight is set but the scenes record no centres "
                             "of mass (meta['com_base_m'])")
        terms["com_offset"] = com_offset_loss(outputs.com_offset, com_offset, com_mask)
        loss = loss + w.com_offset_weight * terms["com_offset"]
    logged = {name: float(value.detach()) for name, value in terms.items()}
    logged["loss"] = float(loss.detach())
    return loss, logged
