"""``suction-grasp export`` from a training checkpoint of the real GraspNet."""

from __future__ import annotations

import pytest
import torch

from model_export.config import TrainConfig
from model_export.export import ExportError, export_checkpoint, load_checkpoint_network
from model_export.export_cli import main
from service.inference.manifest import load_bundle, read_manifest

# torch's dynamo exporter pickles pytree specs through a deprecated isinstance check.
pytestmark = pytest.mark.filterwarnings(
    r"ignore:`isinstance\(treespec, LeafSpec\)` is deprecated:FutureWarning"
)


def test_checkpoint_network_is_rebuilt_from_its_saved_config(small_checkpoint):
    net, cfg, checkpoint = load_checkpoint_network(small_checkpoint)
    assert isinstance(cfg, TrainConfig) and cfg.backbone.num_points == 256
    assert not net.training
    saved = checkpoint["model"]
    for key, value in net.state_dict().items():
        assert torch.equal(value, saved[f"net.{key}"]), key


def test_export_checkpoint_records_config_metrics_and_training(small_checkpoint, tmp_path):
    manifest = export_checkpoint(small_checkpoint, tmp_path / "bundle")
    cfg = TrainConfig.from_dict(manifest.training_config)
    assert manifest.num_points == cfg.backbone.num_points == manifest.preprocess["num_points"]
    assert manifest.metrics == {"test.classifier.f1": 0.42, "test.classifier.top1_cm": 2.5,
                                "test.sampler.coverage": 0.6}
    assert manifest.baseline_metrics == {"test.f1": 0.30, "test.top1_cm": 3.1}
    assert manifest.cup_radius_m == 0.012 and manifest.label_quality_threshold == 0.5
    card = (tmp_path / "bundle" / "MODEL_CARD.md").read_text()
    assert "| test.classifier.f1 | 0.42 | 0.3 |" in card
    assert "split `test`" in manifest.metrics_source
    assert "| test.sampler.coverage | 0.6 | - |" in card
    assert manifest.training["step"] == 8 and manifest.training["checkpoint"] == "checkpoint.pt"
    assert manifest.parity.source == "synthetic" and manifest.parity.sample_indices_equal
    assert manifest.positive_threshold == cfg.classifier.decision_threshold
    load_bundle(tmp_path / "bundle")


def test_card_says_which_run_a_fine_tuned_model_started_from(small_checkpoint, tmp_path):
    export_checkpoint(small_checkpoint, tmp_path / "plain")
    assert "started from" not in (tmp_path / "plain" / "MODEL_CARD.md").read_text()
    checkpoint = torch.load(small_checkpoint, weights_only=False)
    checkpoint["config"] = {**checkpoint["config"], "init_from": "runs/base/best.pt",
                            "freeze": ["backbone"]}
    tuned = tmp_path / "tuned.pt"
    torch.save(checkpoint, tuned)
    export_checkpoint(tuned, tmp_path / "bundle")
    card = (tmp_path / "bundle" / "MODEL_CARD.md").read_text()
    assert "- started from the weights of `runs/base/best.pt`" in card
    assert "frozen: backbone" in card


def test_classifier_candidates_leave_the_sampler_out_and_take_the_best_scores(
        small_checkpoint, tmp_path):
    with_sampler, cfg, _ = load_checkpoint_network(small_checkpoint)
    classifier, _, _ = load_checkpoint_network(small_checkpoint, candidates="classifier")
    assert classifier.sampler is None and with_sampler.sampler is not None
    points = torch.rand(1, cfg.backbone.num_points, 3) * 0.3
    normals = torch.nn.functional.normalize(torch.randn_like(points), dim=-1)
    with torch.no_grad():
        scores, indices, sample_scores = classifier(points, normals)
        reference_scores = with_sampler(points, normals)[0]
    torch.testing.assert_close(scores, reference_scores)  # the same backbone and classifier
    assert indices.shape == (1, cfg.num_samples)
    best = torch.sort(scores, descending=True).values[:, : cfg.num_samples]
    torch.testing.assert_close(sample_scores, best)
    manifest = export_checkpoint(small_checkpoint, tmp_path / "bundle", candidates="classifier")
    assert manifest.exporter["candidates"] == "classifier"
    assert manifest.num_samples == cfg.num_samples
    assert "the best-scored points" in (tmp_path / "bundle" / "MODEL_CARD.md").read_text()
    with pytest.raises(ExportError, match="candidates"):
        load_checkpoint_network(small_checkpoint, candidates="chamfer")


def test_checkpoint_without_config_is_refused(tmp_path):
    path = tmp_path / "bare.pt"
    torch.save({"model": {}}, path)
    with pytest.raises(ExportError, match="saved config"):
        load_checkpoint_network(path)


def test_cli_exports_and_reports(small_checkpoint, tmp_path, capsys):
    out = tmp_path / "cli-bundle"
    assert main(["--checkpoint", str(small_checkpoint), "--out", str(out), "--name", "cli-net",
                 "--version", "1.2.3", "--parity-scenes", "2"]) == 0
    manifest = read_manifest(out)
    assert (manifest.name, manifest.version, manifest.parity.scenes) == ("cli-net", "1.2.3", 2)
    assert manifest.sha256 in capsys.readouterr().out


def test_cli_fails_cleanly_on_a_bad_checkpoint(tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["--checkpoint", str(bad), "--out", str(tmp_path / "x")]) == 1
    assert "nothing written" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
