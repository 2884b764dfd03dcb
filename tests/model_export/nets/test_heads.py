import pytest
import torch

from model_export.nets.classifier import PointClassifier, positive_probability
from model_export.nets.grasp_net import GraspNet, GraspTrainModule
from model_export.nets.pointnet2 import centre_cloud
from model_export.nets.samplers import (
    ChamferSampler,
    SelectionSampler,
    relaxation_bound,
    unique_argmax,
)
from model_export.nets.single_point import SinglePointScorer

N = 256
C = 16


def _features(seed=0, batch=2):
    return torch.randn(batch, N, C, generator=torch.Generator().manual_seed(seed),
                       requires_grad=True)


def _assert_all_grads(module):
    for name, p in module.named_parameters():
        assert p.grad is not None and bool(p.grad.abs().sum() > 0), name


def test_classifier_gives_two_logits_per_point_and_trains(tiny_cfg):
    head = PointClassifier(C, tiny_cfg().classifier)
    logits = head(_features())
    assert logits.shape == (2, N, 2)
    p = positive_probability(logits)
    assert bool(((p >= 0) & (p <= 1)).all())
    logits[..., 1].mean().backward()
    _assert_all_grads(head)


def test_selection_sampler_rows_are_distributions_in_training(tiny_cfg):
    sampler = SelectionSampler(C, tiny_cfg().selection).train()
    selection, idx = sampler(_features())
    assert selection.shape == (2, 8, N) and idx.shape == (2, 8)
    assert torch.allclose(selection.sum(-1), torch.ones(2, 8), atol=1e-5)
    assert bool((selection < 1).all())  # soft, not one-hot
    (selection * torch.arange(N).float()).sum().backward()
    _assert_all_grads(sampler)


def test_selection_sampler_is_one_hot_argmax_at_inference(tiny_cfg):
    sampler = SelectionSampler(C, tiny_cfg().selection)
    sampler(_features())  # one training pass so BN has statistics
    sampler.eval()
    features = _features(seed=1)
    with torch.no_grad():
        selection, idx = sampler(features)
        fast = sampler.indices(features)
    assert idx.dtype == torch.int64 and bool(((idx >= 0) & (idx < N)).all())
    assert torch.equal(fast, idx)
    assert torch.equal(selection.sum(-1), torch.ones(2, 8))
    assert torch.equal(selection.argmax(-1), idx)
    assert set(selection.unique().tolist()) == {0.0, 1.0}


def test_selection_relaxation_noise_changes_the_training_selection(tiny_cfg):
    sampler = SelectionSampler(C, tiny_cfg().selection).train()
    features = _features()
    noise = torch.rand(2, 8, N, generator=torch.Generator().manual_seed(3)) * 0.5
    with torch.no_grad():
        quiet, _ = sampler(features)
        noisy, _ = sampler(features, noise)
    assert not torch.allclose(quiet, noisy)


def test_relaxation_bound_decays_exponentially():
    assert relaxation_bound(0, 0.5, 100) == 1.0
    assert relaxation_bound(100, 0.5, 100) == pytest.approx(0.5)
    assert relaxation_bound(200, 0.5, 100) == pytest.approx(0.25)


def test_chamfer_sampler_soft_projection_weights_in_training(tiny_cfg, cloud):
    cfg = tiny_cfg().chamfer
    sampler = ChamferSampler(C, cfg).train()
    points, _ = cloud()
    xyz = centre_cloud(points)
    generated, weights, idx = sampler(_features(), xyz)
    assert generated.shape == (2, 8, 3)
    assert weights.shape == idx.shape == (2, 8, cfg.projection_k)
    assert torch.allclose(weights.sum(-1), torch.ones(2, 8), atol=1e-5)
    projected = (xyz[0][idx[0]] * weights[0].unsqueeze(-1)).sum(1)
    (projected.square().sum() + sampler.temperature_squared()).backward()
    _assert_all_grads(sampler)


def test_chamfer_sampler_snaps_generated_points_onto_nearest_input_points(tiny_cfg, cloud):
    sampler = ChamferSampler(C, tiny_cfg().chamfer)
    points, _ = cloud()
    xyz = centre_cloud(points)
    sampler(_features(), xyz)
    sampler.eval()
    with torch.no_grad():
        generated, weights, idx = sampler(_features(seed=2), xyz)
        fast = sampler.indices(_features(seed=2), xyz)
    assert torch.equal(weights, torch.ones_like(weights)) and idx.shape == (2, 8, 1)
    assert torch.equal(fast, idx[..., 0])
    nearest = torch.cdist(generated, xyz).argmin(-1)
    assert torch.equal(nearest, idx[..., 0])


def test_single_point_scorer_scores_each_candidate_and_marks_its_neighbourhood(tiny_cfg, cloud):
    cfg = tiny_cfg().single_point
    scorer = SinglePointScorer(cfg)
    points, normals = cloud()
    candidates = torch.tensor([[0, 5, 9], [1, 2, 3]])
    features, inside = scorer.patch(points, normals, candidates)
    assert features.shape == (2, 3, cfg.patch_points, 7) and inside.shape == (2, 3, 16)
    # The nearest patch point is the candidate itself: zero offset, one-hot set.
    assert torch.allclose(features[:, :, 0, :3], torch.zeros(2, 3, 3))
    assert bool((features[:, :, 0, 6] == 1).all())
    logits = scorer(points, normals, candidates)
    assert logits.shape == (2, 3)
    logits.sum().backward()
    _assert_all_grads(scorer)


@pytest.mark.parametrize("sampler", ["selection", "chamfer", "none"])
def test_graspnet_meets_the_export_contract(sampler, tiny_cfg, cloud):
    cfg = tiny_cfg(sampler)
    net = GraspNet.from_config(cfg).eval()
    points, normals = cloud()
    with torch.no_grad():
        scores, idx, sample_scores = net(points, normals)
    m = cfg.num_samples
    assert scores.shape == (2, N) and scores.dtype == torch.float32
    assert bool(((scores >= 0) & (scores <= 1)).all())
    assert idx.shape == (2, m) and idx.dtype == torch.int64
    assert bool(((idx >= 0) & (idx < N)).all())
    assert torch.equal(sample_scores, torch.gather(scores, 1, idx))
    if sampler == "none":
        assert torch.equal(idx, scores.topk(m, dim=1).indices)


@pytest.mark.parametrize("sampler", ["selection", "chamfer", "none"])
def test_train_module_outputs_and_gradients(sampler, tiny_cfg, cloud):
    cfg = tiny_cfg(sampler)
    module = GraspTrainModule(cfg).train()
    points, normals = cloud()
    out = module(points, normals, None, torch.tensor([[0, 1], [2, 3]]))
    assert out.logits.shape == (2, N, 2)
    assert out.single_point_logits.shape == (2, 2)
    loss = out.logits.mean() + out.single_point_logits.mean()
    if sampler == "none":
        assert out.sample_weights is None and out.sample_logits is None
    else:
        assert out.sample_xyz.shape == (2, 8, 3) and out.sample_logits.shape == (2, 8, 2)
        loss = loss + out.sample_xyz.square().mean() + out.sample_logits.mean()
    if sampler == "chamfer":
        loss = loss + out.projection_t2 + out.generated_xyz.square().mean()
    loss.backward()
    _assert_all_grads(module)


def test_unique_argmax_never_repeats_and_keeps_the_first_rows_choice():
    logits = torch.zeros(1, 3, 4)
    logits[0, :, 2] = 5.0  # every row prefers point 2
    logits[0, 1, 0] = 1.0
    idx = unique_argmax(logits)
    assert idx.tolist() == [[2, 0, 1]]  # row 1 falls back to 0, row 2 to the first free


def test_selection_sampler_unique_inference_gives_distinct_indices(tiny_cfg):
    cfg = tiny_cfg(**{"selection.unique_at_inference": True}).selection
    sampler = SelectionSampler(C, cfg)
    sampler(_features())
    sampler.eval()
    with torch.no_grad():
        idx = sampler.indices(_features(seed=4))
    assert all(len(set(row)) == cfg.num_samples for row in idx.tolist())
