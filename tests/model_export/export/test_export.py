"""Export to ONNX: one file, parity with torch checked before writing, a manifest beside it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from model_export.export import (
    PARITY_TOLERANCE,
    ParityError,
    ParityScene,
    check_parity,
    export_graph,
    export_model,
    numeric_metrics,
    scenes_from_records,
    synthetic_scenes,
)
from service.inference.manifest import (
    MANIFEST_FILE,
    MODEL_CARD_FILE,
    MODEL_FILE,
    Manifest,
    load_bundle,
    sha256_file,
)
from service.inference.session import GraspSession

# torch's dynamo exporter pickles pytree specs through a deprecated isinstance check.
pytestmark = pytest.mark.filterwarnings(
    r"ignore:`isinstance\(treespec, LeafSpec\)` is deprecated:FutureWarning"
)

TINY_POINTS = 256
TINY_SAMPLES = 16


class _DivergesInExport(torch.nn.Module):
    """Scores shift only while being exported: an exporter that changes the numbers."""

    def __init__(self, net: torch.nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, points, normals):
        scores, _, _ = self.net(points, normals)
        if torch.onnx.is_in_onnx_export():
            scores = scores * 0.9
        values, indices = torch.topk(scores, TINY_SAMPLES, dim=1)
        return scores, indices, values


class _TinyEpsilon(torch.nn.Module):
    """``d / (d + 1e-9)`` at d = 0: torch gives 0, a graph with the epsilon folded away NaN."""

    def __init__(self, net: torch.nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, points, normals):
        scores, _, _ = self.net(points, normals)
        dist = (points - points[:, :1]).norm(dim=-1)
        scores = scores * (0.5 + 0.5 * dist / (dist + 1e-9))
        values, indices = torch.topk(scores, TINY_SAMPLES, dim=1)
        return scores, indices, values


def test_export_writes_one_self_describing_file(tiny_net, tiny_info, tmp_path):
    manifest = export_model(tiny_net, tmp_path / "bundle", tiny_info)
    files = sorted(p.name for p in (tmp_path / "bundle").iterdir())
    assert files == sorted([MODEL_FILE, MANIFEST_FILE, MODEL_CARD_FILE])
    assert manifest.sha256 == sha256_file(tmp_path / "bundle" / MODEL_FILE)
    assert [s.name for s in manifest.inputs] == ["points", "normals"]
    assert manifest.inputs[0].shape == [1, TINY_POINTS, 3]
    assert manifest.outputs[1].dtype == "int64"
    assert manifest.num_samples == TINY_SAMPLES
    assert manifest.exporter["optimized"] is True
    assert manifest.parity.max_abs_point_score_diff <= PARITY_TOLERANCE
    assert manifest.preprocess == tiny_info.preprocess
    assert manifest.metrics == {"val.f1": 0.5}
    on_disk = Manifest.from_json((tmp_path / "bundle" / MANIFEST_FILE).read_text())
    assert on_disk == manifest
    assert all((tmp_path / "bundle" / name).stat().st_mode & 0o777 == 0o644 for name in files)
    card = (tmp_path / "bundle" / MODEL_CARD_FILE).read_text()
    assert manifest.sha256 in card and "Held-out metrics" in card


def test_exported_model_carries_no_source_paths_of_the_exporting_machine(tiny_net):
    graph = export_graph(tiny_net, TINY_POINTS)
    repo_root = str(Path(__file__).resolve().parents[3]).encode()
    assert repo_root not in graph.onnx_bytes
    assert b"stack_trace" not in graph.onnx_bytes


def test_exported_graph_matches_torch_on_fixed_scenes(tiny_net):
    graph = export_graph(tiny_net, TINY_POINTS)
    session = GraspSession(graph.onnx_bytes)
    for scene in synthetic_scenes(TINY_POINTS, count=3):
        with torch.no_grad():
            ref = [t[0].numpy() for t in tiny_net(torch.from_numpy(scene.points_m)[None],
                                                  torch.from_numpy(scene.normals)[None])]
        got = session.run(scene.points_m, scene.normals)
        np.testing.assert_allclose(got.point_scores, ref[0], atol=PARITY_TOLERANCE)
        np.testing.assert_array_equal(got.sample_indices, ref[1])
        np.testing.assert_allclose(got.sample_scores, ref[2], atol=PARITY_TOLERANCE)


def test_export_refuses_to_write_when_parity_fails(tiny_net, tiny_info, tmp_path):
    out = tmp_path / "bundle"
    with pytest.raises(ParityError, match="score difference"):
        export_model(_DivergesInExport(tiny_net).eval(), out, tiny_info)
    assert not out.exists()


def test_export_drops_optimiser_when_it_folds_a_tiny_epsilon(tiny_net, tiny_info, tmp_path):
    manifest = export_model(_TinyEpsilon(tiny_net).eval(), tmp_path / "bundle", tiny_info)
    assert manifest.exporter["optimized"] is False
    bundle = load_bundle(tmp_path / "bundle")
    scene = synthetic_scenes(TINY_POINTS, count=1)[0]
    assert np.all(np.isfinite(bundle.session.run(scene.points_m, scene.normals).point_scores))


def test_parity_reports_differing_sampled_points(tiny_net):
    graph = export_graph(tiny_net, TINY_POINTS)
    scene = synthetic_scenes(TINY_POINTS, count=1)[0]

    class Reversed(torch.nn.Module):
        def forward(self, points, normals):
            scores, indices, values = tiny_net(points, normals)
            return scores, indices.flip(1), values.flip(1)

    with pytest.raises(ParityError, match="sampled points differ"):
        check_parity(Reversed(), graph.onnx_bytes, [scene], source="synthetic",
                     tolerance=1.0)


def test_synthetic_scenes_are_reproducible_and_fps_ordered():
    first = synthetic_scenes(TINY_POINTS, count=2)
    again = synthetic_scenes(TINY_POINTS, count=2)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a.points_m, b.points_m)
        assert a.points_m.shape == (TINY_POINTS, 3) and a.points_m.dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(a.normals, axis=1), 1.0, atol=1e-5)
    # FPS order: the 2nd point is the farthest from the 1st.
    scene = first[0]
    dist = np.linalg.norm(scene.points_m - scene.points_m[0], axis=1)
    assert np.argmax(dist) == 1


def test_scenes_from_records_skips_empty_clouds():
    rng = np.random.default_rng(0)

    class Record:
        def __init__(self, n, scene_id):
            self.points_base_m = rng.uniform(size=(n, 3)).astype(np.float32)
            normals = rng.normal(size=(n, 3))
            self.normals_base = (normals / np.linalg.norm(normals, axis=1, keepdims=True))
            self.scene_id = scene_id

    scenes = scenes_from_records([Record(0, "empty"), Record(500, "a"), Record(100, "b")],
                                 TINY_POINTS, count=5)
    assert [s.label for s in scenes] == ["a", "b"]
    assert all(isinstance(s, ParityScene) and s.points_m.shape == (TINY_POINTS, 3) for s in scenes)


def test_numeric_metrics_flattens_evaluation_json():
    evaluation = json.loads('{"val": {"f1": 0.6, "top1_cm": 1.5, "n": 12, "ok": true, '
                            '"name": "x", "bad": NaN}}')
    assert numeric_metrics(evaluation) == {"val.f1": 0.6, "val.top1_cm": 1.5, "val.n": 12.0}
