"""PointNet++ with multi-scale grouping (METHOD.md §2), exportable to ONNX.

Layout is channels-last throughout: points ``(B, N, 3)``, features ``(B, N, C)``.

Design choices that make export and CPU speed work:

* The input cloud arrives in farthest-point order (the service's preprocessing and the
  data engine both guarantee it), so the centroids of a level are the *first*
  ``num_centroids`` points of the level above: a slice, no FPS inside the graph.
* Ball query is pairwise squared distances + ``topk`` (the k nearest), with the
  neighbours beyond the radius replaced by the nearest one, as PointNet++ pads a
  ball holding fewer than k points. k-NN for interpolation is the same ``topk``.
* The cloud is centred on its mean inside the graph, so callers feed raw
  base-frame points; all geometry below works on the centred cloud (small coordinates
  keep the ``|a|^2 + |b|^2 - 2ab`` distances accurate in float32).
* Neighbour ties (equal distances are common: depth is quantised to millimetres on a
  pixel grid, and padding repeats points) are broken by ONNX TopK's lower-index rule;
  the export's torch reference reproduces it (``lowest_index_ties``).
* A neighbour's pooled features are scaled by a weight that falls from 1 to 0 over
  the outer band of the ball (``ball_edge_weights``, from the exact gathered offsets),
  so the output is continuous in the points: a neighbour that float32 rounding puts
  just inside or just outside the ball (torch and onnxruntime round the distance
  matrix differently) changes the result by a rounding error, not by a whole feature.
* Epsilons are >= 1e-6: torch 2.13's dynamo exporter deletes added constants <= 1e-8.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import torch
from torch import Tensor, nn

from model_export.config import BackboneConfig, SetAbstractionConfig

#: Added to squared distances before inverting them in the interpolation, m^2.
#: (1 mm)^2: a point closer than this to a coarse point takes that point's feature.
INTERPOLATION_EPS_M2 = 1e-6
#: Neighbours beyond this fraction of a ball's radius are faded out linearly in the
#: squared distance, reaching weight 0 at the radius.
BALL_EDGE_START = 0.8


_LOWEST_INDEX_TIES = False


@contextmanager
def lowest_index_ties() -> Iterator[None]:
    """Within this block ``top_k`` breaks ties by the lower index, as ONNX's TopK is
    specified to (torch's ``topk`` leaves ties in no defined order). The export's
    parity reference runs in it; training does not need it and keeps ``topk``."""
    global _LOWEST_INDEX_TIES
    previous, _LOWEST_INDEX_TIES = _LOWEST_INDEX_TIES, True
    try:
        yield
    finally:
        _LOWEST_INDEX_TIES = previous


def top_k(values: Tensor, k: int, largest: bool) -> tuple[Tensor, Tensor]:
    """The k largest (or smallest) entries of the last axis, sorted, and their indices;
    exported as ONNX TopK. In ``lowest_index_ties`` a stable sort gives TopK's exact
    tie order."""
    if _LOWEST_INDEX_TIES:
        sorted_values, order = torch.sort(values, dim=-1, descending=largest, stable=True)
        return sorted_values[..., :k], order[..., :k]
    result = torch.topk(values, k, dim=-1, largest=largest, sorted=True)
    return result.values, result.indices


_EXACT_DISTANCES = False


@contextmanager
def exact_distances() -> Iterator[None]:
    """Within this block (tracing included) pairwise distances are formed from the
    coordinate differences, squared and added in a fixed order: each step one exactly
    rounded float32 operation, so torch and onnxruntime compute the same bits and rank
    near-equal neighbours alike. About 2x slower in onnxruntime than the ``bmm`` form;
    the export falls back to it only when the ``bmm`` graph fails parity."""
    global _EXACT_DISTANCES
    previous, _EXACT_DISTANCES = _EXACT_DISTANCES, True
    try:
        yield
    finally:
        _EXACT_DISTANCES = previous


def square_distance_unclamped(a: Tensor, b: Tensor) -> Tensor:
    """Pairwise squared distances (B, S, 3), (B, N, 3) -> (B, S, N); rounding can make
    entries near 0 slightly negative, which only comparisons and ``top_k`` tolerate."""
    if _EXACT_DISTANCES:
        # One (B, S, N) difference per coordinate, from (B, S, 1) and (B, 1, N) slices:
        # no (B, S, N, 3) tensor to slice apart.
        dx = a[..., 0:1] - b[..., 0].unsqueeze(1)
        dy = a[..., 1:2] - b[..., 1].unsqueeze(1)
        dz = a[..., 2:3] - b[..., 2].unsqueeze(1)
        return dx * dx + dy * dy + dz * dz
    # One bmm on augmented vectors, [a, |a|^2, 1] . [-2b, 1, |b|^2], so the (B, S, N)
    # result is allocated once instead of once per term (measured 2x faster in
    # onnxruntime than forming the coordinate differences).
    ones_a = torch.ones_like(a[..., :1])
    ones_b = torch.ones_like(b[..., :1])
    a_aug = torch.cat([a, (a * a).sum(-1, keepdim=True), ones_a], dim=-1)
    b_aug = torch.cat([-2.0 * b, ones_b, (b * b).sum(-1, keepdim=True)], dim=-1)
    return torch.bmm(a_aug, b_aug.transpose(1, 2))


def square_distance(a: Tensor, b: Tensor) -> Tensor:
    """Pairwise squared Euclidean distances.

    Args:
        a: (B, S, 3) float32.
        b: (B, N, 3) float32.

    Returns:
        (B, S, N) float32, clamped at 0 against rounding.
    """
    return square_distance_unclamped(a, b).clamp_min(0.0)


def gather_points(values: Tensor, index: Tensor) -> Tensor:
    """Gather rows of ``values`` by ``index`` along the point axis.

    Args:
        values: (B, N, C).
        index: (B, ...) int64 into N.

    Returns:
        (B, ..., C).
    """
    batch, n, channels = values.shape
    # Whole rows of the flattened (B * N, C) table (one ONNX Gather on axis 0): no
    # (B, ..., C) index tensor to expand, as a per-element gather needs (measured 23 %
    # faster inference of the bundled graph in onnxruntime, the same values).
    offset = (torch.arange(batch, device=values.device) * n).unsqueeze(1)
    rows = (index.reshape(batch, -1) + offset).reshape(-1)
    out = values.reshape(batch * n, channels).index_select(0, rows)
    return out.reshape(*index.shape, channels)


def ball_query(centroids: Tensor, points: Tensor, radius_m: float, k: int) -> Tensor:
    """Indices of the k nearest points within ``radius_m`` of each centroid.

    Slots whose neighbour lies beyond the radius repeat the nearest neighbour, so
    max pooling over the group sees each in-ball point and nothing outside. The
    centroid is itself a point of the cloud, so the nearest is always in the ball.

    Args:
        centroids: (B, S, 3).
        points: (B, N, 3), N >= k.
        radius_m: ball radius in metres.
        k: samples per ball.

    Returns:
        (B, S, k) int64 indices into N.
    """
    return multi_ball_query(centroids, points, (radius_m,), (k,))[0]


def multi_ball_query(centroids: Tensor, points: Tensor, radii_m: Sequence[float],
                     ks: Sequence[int]) -> list[Tensor]:
    """``ball_query`` at several (radius, k) scales from one distance matrix and one
    ``topk``: the k nearest of a smaller k are the first k of a larger one.

    Returns:
        one (B, S, k_i) int64 tensor per scale.
    """
    sq = square_distance_unclamped(centroids.detach(), points.detach())
    k_max = min(max(ks), points.shape[1])
    sq_sorted, idx_sorted = top_k(sq, k_max, largest=False)
    nearest = idx_sorted[:, :, :1]
    out = []
    for radius, k in zip(radii_m, ks, strict=True):
        k = min(k, k_max)
        idx = idx_sorted[:, :, :k]
        outside = sq_sorted[:, :, :k] > radius * radius
        out.append(torch.where(outside, nearest.expand_as(idx), idx))
    return out


def ball_edge_weights(offsets_m: Tensor, radius_m: float) -> Tensor:
    """(..., 3) neighbour-minus-centroid offsets -> (..., 1) weights in [0, 1]: 1 inside
    ``BALL_EDGE_START`` of the radius, falling linearly in the squared distance to 0
    at the radius. Computed from the exact offsets, not the distance matrix."""
    sq = (offsets_m * offsets_m).sum(dim=-1, keepdim=True)
    inner = (BALL_EDGE_START * radius_m) ** 2
    outer = radius_m * radius_m
    return ((outer - sq) * (1.0 / (outer - inner))).clamp(0.0, 1.0)


def knn(queries: Tensor, points: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """k nearest points of each query.

    Returns:
        squared distances (B, S, k) and indices (B, S, k) int64, nearest first.
    """
    sq = square_distance_unclamped(queries, points)
    sq_k, idx = top_k(sq, min(k, points.shape[1]), largest=False)
    return sq_k.clamp_min(0.0), idx


class SharedMLP(nn.Module):
    """Linear (no bias) + BatchNorm + ReLU per layer, applied to the last axis of a
    tensor of any rank: (..., C_in) -> (..., C_out). The 1x1 convolution of
    PointNet, written channels-last."""

    def __init__(self, in_channels: int, widths: Sequence[int]) -> None:
        super().__init__()
        self.linears = nn.ModuleList()
        self.norms = nn.ModuleList()
        for width in widths:
            self.linears.append(nn.Linear(in_channels, width, bias=False))
            self.norms.append(nn.BatchNorm1d(width))
            in_channels = width
        self.out_channels = in_channels

    def forward(self, x: Tensor) -> Tensor:
        shape = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])
        for linear, norm in zip(self.linears, self.norms, strict=True):
            x = torch.relu(norm(linear(x)))
        return x.reshape(*shape, x.shape[-1])


class GroupMLP(nn.Module):
    """The shared MLP of one ball, [rel_xyz, f_j] -> max over the ball, with its first
    layer split by linearity: W [rel, f_j] = W_r rel + W_f f_j. W_f runs once per point
    (N rows) instead of once per grouped slot (S * K rows), and the gather moves the
    narrower projected features. Same function as the plain MLP, several times cheaper.
    """

    def __init__(self, in_channels: int, widths: Sequence[int]) -> None:
        super().__init__()
        first = widths[0]
        self.project_features = nn.Linear(in_channels, first, bias=False)
        self.project_xyz = nn.Linear(3, first, bias=False)
        self.first_norm = nn.BatchNorm1d(first)
        self.rest = SharedMLP(first, widths[1:])
        self.out_channels = self.rest.out_channels if len(widths) > 1 else first

    def forward(self, rel_xyz: Tensor, projected: Tensor, weights: Tensor) -> Tensor:
        """rel_xyz (B, S, K, 3), gathered ``project_features`` output (B, S, K, W1),
        neighbour weights (B, S, K, 1) in [0, 1] -> pooled (B, S, C_out).

        The features after the last ReLU are >= 0, so scaling them by a weight near 0
        removes a neighbour from the max smoothly."""
        x = projected + self.project_xyz(rel_xyz)
        shape = x.shape[:-1]
        x = torch.relu(self.first_norm(x.reshape(-1, x.shape[-1]))).reshape(*shape, -1)
        # max() rather than amax(): its backward scatters through the argmax instead of
        # building an equality mask over every grouped slot.
        return (self.rest(x) * weights).max(dim=2).values


class SetAbstractionMSG(nn.Module):
    """One multi-scale-grouping set abstraction level.

    Centroids are the first ``num_centroids`` input points. For each scale: ball
    query, relative coordinates divided by the radius (PointNeXt's normalisation),
    concatenated with the neighbours' features, a shared MLP, max pool over the ball.
    The scales' outputs are concatenated.
    """

    def __init__(self, cfg: SetAbstractionConfig, in_channels: int) -> None:
        super().__init__()
        self.num_centroids = cfg.num_centroids
        self.radii_m = tuple(float(r) for r in cfg.radii_m)
        self.num_samples = tuple(int(k) for k in cfg.num_samples)
        self.mlps = nn.ModuleList(GroupMLP(in_channels, cfg.mlp_widths) for _ in self.radii_m)
        self.out_channels = sum(m.out_channels for m in self.mlps)

    def forward(self, xyz: Tensor, features: Tensor) -> tuple[Tensor, Tensor]:
        """(B, N, 3), (B, N, C) -> centroids (B, S, 3), features (B, S, C_out)."""
        centroids = xyz[:, : self.num_centroids]
        groups = multi_ball_query(centroids, xyz, self.radii_m, self.num_samples)
        outputs = []
        for radius, idx, mlp in zip(self.radii_m, groups, self.mlps, strict=True):
            offsets = gather_points(xyz, idx) - centroids.unsqueeze(2)
            weights = ball_edge_weights(offsets.detach(), radius)
            projected = gather_points(mlp.project_features(features), idx)
            outputs.append(mlp(offsets * (1.0 / radius), projected, weights))
        return centroids, torch.cat(outputs, dim=-1)


class FeaturePropagation(nn.Module):
    """Inverse-squared-distance interpolation over the k nearest coarse points
    (eq. 3.2 with p = 2), concatenated with the skip features, then a shared MLP."""

    def __init__(self, coarse_channels: int, skip_channels: int, widths: Sequence[int],
                 k: int = 3) -> None:
        super().__init__()
        self.k = k
        self.mlp = SharedMLP(coarse_channels + skip_channels, widths)
        self.out_channels = self.mlp.out_channels

    def forward(self, fine_xyz: Tensor, coarse_xyz: Tensor, fine_features: Tensor,
                coarse_features: Tensor) -> Tensor:
        """(B, N, 3), (B, S, 3), (B, N, C_skip), (B, S, C) -> (B, N, C_out)."""
        sq, idx = knn(fine_xyz.detach(), coarse_xyz.detach(), self.k)
        weights = 1.0 / (sq + INTERPOLATION_EPS_M2)
        weights = weights / weights.sum(dim=-1, keepdim=True)
        # Broadcast multiply-and-sum: a batched (1 x k) @ (k x C) matmul per point is
        # several times slower on CPU, forward and backward.
        interpolated = (gather_points(coarse_features, idx) * weights.unsqueeze(-1)).sum(dim=2)
        return self.mlp(torch.cat([interpolated, fine_features], dim=-1))


#: Number of object-context channels (``service.scene.context.CONTEXT_CHANNELS``).
CONTEXT_CHANNELS = 8
#: The context's metres are multiplied by this at the stem (decimetres: O(1) values).
CONTEXT_INPUT_SCALE = 10.0


def centre_cloud(points: Tensor) -> Tensor:
    """Subtract each cloud's mean: (B, N, 3) -> (B, N, 3)."""
    return points - points.mean(dim=1, keepdim=True)


class PointNet2Backbone(nn.Module):
    """Input stem + MSG set abstraction levels + feature propagation to every point.

    forward(points (B, N, 3) raw metres, in farthest-point order; normals (B, N, 3))
        -> per-point features (B, N, F) float32, F = ``out_channels``.
    The normals are ignored when ``use_normals`` is False (the ablation). With
    ``context_features`` a third input, context (B, N, 8) in metres (and a 0/1 flag),
    joins the stem's input, scaled by ``CONTEXT_INPUT_SCALE``.
    """

    def __init__(self, cfg: BackboneConfig) -> None:
        super().__init__()
        self.use_normals = cfg.use_normals
        self.use_context = cfg.context_features
        stem_in = (6 if cfg.use_normals else 3) + (CONTEXT_CHANNELS if cfg.context_features
                                                    else 0)
        self.stem = SharedMLP(stem_in, cfg.stem_widths)
        self.levels = nn.ModuleList()
        channels = [self.stem.out_channels]
        for level_cfg in cfg.levels:
            level = SetAbstractionMSG(level_cfg, channels[-1])
            self.levels.append(level)
            channels.append(level.out_channels)
        self.propagations = nn.ModuleList()
        coarse = channels[-1]
        for depth, widths in enumerate(cfg.fp_widths):
            skip = channels[-2 - depth]
            fp = FeaturePropagation(coarse, skip, widths, cfg.interpolation_k)
            self.propagations.append(fp)
            coarse = fp.out_channels
        self.out_channels = coarse

    def forward(self, points: Tensor, normals: Tensor, context: Tensor | None = None) -> Tensor:
        xyz = centre_cloud(points)
        parts = [xyz, normals] if self.use_normals else [xyz]
        if self.use_context:
            if context is None:
                raise ValueError("this backbone takes an object-context input (B, N, "
                                 f"{CONTEXT_CHANNELS}); none was given")
            parts.append(context * CONTEXT_INPUT_SCALE)
        stem_in = torch.cat(parts, dim=-1) if len(parts) > 1 else xyz
        xyz_levels = [xyz]
        feature_levels = [self.stem(stem_in)]
        for level in self.levels:
            new_xyz, new_features = level(xyz_levels[-1], feature_levels[-1])
            xyz_levels.append(new_xyz)
            feature_levels.append(new_features)
        features = feature_levels[-1]
        for depth, fp in enumerate(self.propagations):
            fine = -2 - depth
            features = fp(xyz_levels[fine], xyz_levels[fine + 1], feature_levels[fine], features)
        return features
