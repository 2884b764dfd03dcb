import itertools

import pytest
import torch

from model_export.nets.pointnet2 import (
    BALL_EDGE_START,
    FeaturePropagation,
    PointNet2Backbone,
    SetAbstractionMSG,
    ball_edge_weights,
    ball_query,
    square_distance,
)

TINY_POINTS = 256


def test_square_distance_matches_cdist(cloud):
    a, _ = cloud(2, 20, seed=1)
    b, _ = cloud(2, 30, seed=2)
    assert torch.allclose(square_distance(a, b), torch.cdist(a, b) ** 2, atol=1e-5)


def _reference_ball_query(centroids, points, radius, k):
    """Slow loop: nearest k within radius, padded with the nearest."""
    out = torch.empty(centroids.shape[0], centroids.shape[1], k, dtype=torch.long)
    for b, s in itertools.product(range(centroids.shape[0]), range(centroids.shape[1])):
        d = ((points[b] - centroids[b, s]) ** 2).sum(-1)
        order = torch.argsort(d)[:k]
        inside = [int(i) for i in order if d[i] <= radius * radius]
        out[b, s] = torch.tensor(inside + [inside[0]] * (k - len(inside)))
    return out


def test_ball_query_matches_slow_reference(cloud):
    points, _ = cloud(2, 64, seed=3)
    centroids = points[:, :10]
    got = ball_query(centroids, points, 0.08, 8)
    want = _reference_ball_query(centroids, points, 0.08, 8)
    assert torch.equal(got, want)


def test_ball_query_never_returns_points_outside_the_radius(cloud):
    points, _ = cloud(1, 128, seed=4)
    idx = ball_query(points[:, :16], points, 0.05, 16)
    grouped = points[0][idx[0]]
    d = (grouped - points[0, :16].unsqueeze(1)).norm(dim=-1)
    assert bool((d <= 0.05 + 1e-6).all())


def test_backbone_shapes_and_every_parameter_gets_a_gradient(tiny_cfg, cloud):
    cfg = tiny_cfg()
    net = PointNet2Backbone(cfg.backbone)
    points, normals = cloud()
    features = net(points, normals)
    assert features.shape == (2, TINY_POINTS, cfg.backbone.feature_width)
    features.square().mean().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and bool(p.grad.abs().sum() > 0), name


def _prefix_preserving_permutation(levels, n, seed):
    """Shuffle within [0, n_L), [n_L, n_{L-1}), ..., [n_1, N): every centroid prefix
    keeps its set of points."""
    g = torch.Generator().manual_seed(seed)
    bounds = [0] + sorted(levels) + [n]
    parts = [lo + torch.randperm(hi - lo, generator=g) for lo, hi in itertools.pairwise(bounds)]
    return torch.cat(parts)


def test_backbone_outputs_permute_with_a_prefix_preserving_permutation(tiny_cfg, cloud):
    cfg = tiny_cfg()
    net = PointNet2Backbone(cfg.backbone).eval()
    points, normals = cloud(seed=5)
    perm = _prefix_preserving_permutation([lv.num_centroids for lv in cfg.backbone.levels],
                                          TINY_POINTS, seed=6)
    assert not torch.equal(perm, torch.arange(TINY_POINTS))
    with torch.no_grad():
        base = net(points, normals)
        permuted = net(points[:, perm], normals[:, perm])
    assert torch.allclose(permuted, base[:, perm], atol=1e-5)


def test_set_abstraction_is_invariant_to_order_of_non_centroid_points(tiny_cfg, cloud):
    cfg = tiny_cfg()
    level = SetAbstractionMSG(cfg.backbone.levels[0], in_channels=5).eval()
    points, _ = cloud(seed=7)
    features = torch.randn(2, TINY_POINTS, 5, generator=torch.Generator().manual_seed(8))
    s = cfg.backbone.levels[0].num_centroids
    perm = torch.cat([torch.arange(s), s + torch.randperm(TINY_POINTS - s)])
    with torch.no_grad():
        _, base = level(points, features)
        _, permuted = level(points[:, perm], features[:, perm])
    assert torch.allclose(base, permuted, atol=1e-5)


def test_feature_propagation_interpolation_reproduces_coarse_features_at_their_points(cloud):
    fp = FeaturePropagation(coarse_channels=4, skip_channels=0, widths=[4]).eval()
    points, _ = cloud(1, 32, seed=9)
    coarse = points[:, :8]
    coarse_features = torch.randn(1, 8, 4)
    captured = {}
    fp.mlp.register_forward_pre_hook(lambda _m, args: captured.setdefault("x", args[0]))
    with torch.no_grad():
        fp(points, coarse, points[..., :0], coarse_features)
    interpolated = captured["x"][:, :8]
    assert torch.allclose(interpolated, coarse_features, atol=1e-2)


def test_backbone_is_translation_invariant_because_it_centres_the_cloud(tiny_cfg, cloud):
    net = PointNet2Backbone(tiny_cfg().backbone).eval()
    points, normals = cloud(seed=10)
    with torch.no_grad():
        a = net(points, normals)
        b = net(points + torch.tensor([1.5, -2.0, 0.7]), normals)
    assert torch.allclose(a, b, atol=1e-4)


@pytest.mark.parametrize("use_normals", [True, False])
def test_normals_flag_decides_whether_normals_change_the_output(use_normals, tiny_cfg, cloud):
    cfg = tiny_cfg()
    cfg = cfg.model_copy(update={"backbone": cfg.backbone.model_copy(
        update={"use_normals": use_normals})})
    net = PointNet2Backbone(cfg.backbone).eval()
    points, normals = cloud(seed=11)
    with torch.no_grad():
        changed = not torch.allclose(net(points, normals), net(points, -normals))
    assert changed == use_normals


def test_ball_edge_weights_fade_from_one_to_zero_over_the_outer_band():
    radius = 0.1
    distances = torch.tensor([0.0, 0.5, BALL_EDGE_START, 0.9, 1.0, 1.2]) * radius
    offsets = torch.stack([distances, torch.zeros(6), torch.zeros(6)], dim=-1)
    weights = ball_edge_weights(offsets, radius)[:, 0]
    inner_sq, outer_sq = (BALL_EDGE_START * radius) ** 2, radius**2
    expected = torch.tensor([1.0, 1.0, 1.0, (outer_sq - (0.09) ** 2) / (outer_sq - inner_sq), 0.0,
                             0.0])
    assert torch.allclose(weights, expected, atol=1e-6)


def test_set_abstraction_is_continuous_when_a_neighbour_crosses_the_radius(tiny_cfg, cloud):
    """A point moved from just inside to just outside a ball changes the pooled features
    by about the move, not by a whole feature (what keeps torch and onnxruntime, which
    round distances differently, within the export's parity tolerance)."""
    cfg = tiny_cfg()
    level_cfg = cfg.backbone.levels[0]
    level = SetAbstractionMSG(level_cfg, in_channels=5).eval()
    points, _ = cloud(batch=1, seed=3)
    features = torch.rand(1, TINY_POINTS, 5, generator=torch.Generator().manual_seed(4)) * 5
    radius = level_cfg.radii_m[0]
    centroid = points[0, 0]
    direction = torch.tensor([1.0, 0.0, 0.0])
    outputs = []
    for r in (radius * (1 - 1e-4), radius * (1 + 1e-4)):
        moved = points.clone()
        moved[0, -1] = centroid + r * direction
        with torch.no_grad():
            outputs.append(level(moved, features)[1][0, 0])
    assert (outputs[0] - outputs[1]).abs().max() < 1e-3
