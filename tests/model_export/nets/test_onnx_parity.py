"""torch vs onnxruntime parity of the exported GraspNet (the export contract)."""

import numpy as np
import onnxruntime as ort
import pytest
import torch

from model_export.nets.grasp_net import GraspNet

pytestmark = [
    pytest.mark.slow,
    # torch's own exporter code calls its deprecated pytree LeafSpec check.
    pytest.mark.filterwarnings("ignore:`isinstance\\(treespec, LeafSpec\\)` is deprecated"
                               ":FutureWarning"),
    # Naming the same batch axis on both inputs makes the exporter say one name is
    # dropped; the exported graph still calls both axes "batch".
    pytest.mark.filterwarnings("ignore:# The axis name. batch will not be used:UserWarning"),
]

INPUT_NAMES = ["points", "normals"]
OUTPUT_NAMES = ["point_scores", "sample_indices", "sample_scores"]
SCORE_TOLERANCE = 1e-4


@pytest.mark.parametrize(("sampler", "overrides"), [
    ("selection", {}),
    ("selection", {"selection.unique_at_inference": True}),
    ("chamfer", {}),
    ("none", {}),
])
def test_onnxruntime_matches_torch_with_dynamic_batch(sampler, overrides, tiny_cfg, cloud,
                                                      tmp_path):
    net = GraspNet.from_config(tiny_cfg(sampler, **overrides))
    points, normals = cloud(batch=3, seed=1)
    net.train()
    net(points, normals)  # BN running statistics that are not the identity
    net.eval()
    path = tmp_path / "model.onnx"
    torch.onnx.export(net, (points[:2], normals[:2]), str(path), dynamo=True,
                      external_data=False, input_names=INPUT_NAMES, output_names=OUTPUT_NAMES,
                      dynamic_shapes=({0: "batch"}, {0: "batch"}))
    assert not (tmp_path / "model.onnx.data").exists()
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for b in (1, 3):
        with torch.no_grad():
            want = [t.numpy() for t in net(points[:b], normals[:b])]
        got = session.run(OUTPUT_NAMES, {"points": points[:b].numpy(),
                                         "normals": normals[:b].numpy()})
        assert got[1].dtype == np.int64
        np.testing.assert_array_equal(got[1], want[1])
        np.testing.assert_allclose(got[0], want[0], atol=SCORE_TOLERANCE, rtol=0)
        np.testing.assert_allclose(got[2], want[2], atol=SCORE_TOLERANCE, rtol=0)


@pytest.mark.parametrize("sampler", ["selection", "none"])
def test_parity_holds_on_a_cloud_full_of_distance_ties(sampler, tiny_cfg, tmp_path):
    """Points on a 5 mm lattice, most of them twice (as cyclic padding repeats a small
    cloud): many neighbour distances tie exactly, and copies score alike. torch's
    ``topk`` leaves the order of ties open, and the ``bmm`` distance matrix turns exact
    ties into near-ties that each runtime rounds its own way; with ``exact_distances``
    (the export's fallback) and ``lowest_index_ties`` the reference takes ONNX TopK's
    order, and matches."""
    from model_export.nets.pointnet2 import exact_distances, lowest_index_ties

    torch.manual_seed(11)
    net = GraspNet.from_config(tiny_cfg(sampler))
    rng = np.random.default_rng(5)
    grid = np.round(rng.uniform([0, 0, 0], [0.2, 0.15, 0.03], (160, 3)) / 0.005) * 0.005
    xyz = np.concatenate([grid, grid])[:256] + np.array([0.4, -0.1, 0.05])
    points = torch.from_numpy(xyz.astype(np.float32))[None]
    normals = torch.zeros_like(points)
    normals[..., 2] = 1.0
    net.train()
    net(torch.cat([points, points + 0.003]), torch.cat([normals, normals]))
    net.eval()
    path = tmp_path / "model.onnx"
    with exact_distances():
        torch.onnx.export(net, (points, normals), str(path), dynamo=True, external_data=False,
                          input_names=INPUT_NAMES, output_names=OUTPUT_NAMES)
        with torch.no_grad(), lowest_index_ties():
            want = [t.numpy() for t in net(points, normals)]
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run(OUTPUT_NAMES, {"points": points.numpy(), "normals": normals.numpy()})
    # The same points: copies of one point score alike up to rounding, so which copy
    # comes first is not defined; its coordinates are.
    np.testing.assert_array_equal(xyz[got[1][0]], xyz[want[1][0]])
    np.testing.assert_allclose(got[0], want[0], atol=SCORE_TOLERANCE, rtol=0)
    np.testing.assert_allclose(got[2], want[2], atol=SCORE_TOLERANCE, rtol=0)
