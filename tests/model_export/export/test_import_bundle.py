"""A model bundle rebuilt into a trainable network (``suction-grasp import``, ``init_from``)."""

from __future__ import annotations

import copy
import json
import shutil

import numpy as np
import pytest
import torch

from model_export.config import TrainConfig
from model_export.export import (
    ExportError,
    export_checkpoint,
    load_checkpoint_network,
    synthetic_scenes,
)
from model_export.export_cli import main as export_main
from model_export.import_bundle import import_bundle, reexport_bundle, write_checkpoint
from model_export.import_cli import main
from model_export.nets.classifier import positive_probability
from model_export.nets.grasp_net import GraspTrainModule
from model_export.train import initialise_from
from service.inference.manifest import (
    MANIFEST_FILE,
    canonical_json_sha256,
    load_bundle,
    read_manifest,
)
from service.models import bundled_model_dir

pytestmark = pytest.mark.filterwarnings(
    r"ignore:`isinstance\(treespec, LeafSpec\)` is deprecated:FutureWarning"
)

#: Calibration scenes of the bundled model's tests (the exporter's synthetic clouds).
CALIBRATION = 24


def _batch(scenes):
    return (torch.stack([torch.from_numpy(s.points_m) for s in scenes]),
            torch.stack([torch.from_numpy(s.normals) for s in scenes]))


def _scores(net, points, normals, *, train_mode: bool) -> torch.Tensor:
    """Per-point scores of the eval graph, or with the norms normalising by the batch (on
    a copy: a training-mode pass moves the norms' running statistics)."""
    net = copy.deepcopy(net).train(train_mode)
    with torch.no_grad():
        return positive_probability(net.classifier(net.backbone(points, normals)))


@pytest.fixture(scope="module")
def small_bundle(small_checkpoint, tmp_path_factory):
    """The small checkpoint exported once; tests work on copies."""
    out = tmp_path_factory.mktemp("small-bundle") / "bundle"
    export_checkpoint(small_checkpoint, out)
    return out


@pytest.fixture(scope="module")
def bundled():
    directory = bundled_model_dir()
    if directory is None:
        pytest.skip("no bundled model in this checkout")
    return directory


@pytest.fixture(scope="module")
def imported(bundled):
    manifest = load_bundle(bundled).manifest
    scenes = synthetic_scenes(manifest.num_points, CALIBRATION, seed=11)
    return import_bundle(bundled, scenes)


def test_the_bundled_model_is_rebuilt_and_reproduces_its_graph(imported):
    assert imported.parity.sample_indices_equal
    assert imported.parity.max_abs_point_score_diff < 1e-4
    # Every Linear of a SharedMLP had its norm folded into it by the exporter's optimiser.
    assert len(imported.folded_norms) == 17
    assert all(".norms." in name for name in imported.folded_norms)


def test_re_created_norms_carry_real_statistics_so_training_starts_from_the_model(
        imported):
    """In training a norm divides by its batch's statistics; with identity statistics the
    first fine-tune step would see a different network. Calibrated, batch-normalised
    scores stay close to the graph's."""
    net = imported.net
    held_out = synthetic_scenes(imported.config.backbone.num_points, 8, seed=12)
    points, normals = _batch(held_out)
    reference = _scores(net, points, normals, train_mode=False)
    calibrated = (_scores(net, points, normals, train_mode=True) - reference).abs().mean()
    modules = dict(net.named_modules())
    saved = {n: {k: v.clone() for k, v in modules[n].state_dict().items()}
             for n in imported.folded_norms}
    for name in imported.folded_norms:  # what the graph alone gives: identity statistics
        norm = modules[name]
        with torch.no_grad():
            norm.bias.sub_(norm.running_mean)
            norm.running_mean.zero_()
            norm.running_var.fill_(1.0 - norm.eps)
            norm.weight.fill_(1.0)
    assert torch.allclose(_scores(net, points, normals, train_mode=False), reference, atol=1e-5)
    identity = (_scores(net, points, normals, train_mode=True) - reference).abs().mean()
    for name, state in saved.items():
        modules[name].load_state_dict(state)
    assert calibrated < 0.05
    assert identity > 2 * calibrated


def test_an_exported_checkpoint_comes_back_as_the_same_function(small_checkpoint, small_bundle,
                                                                tmp_path):
    original, cfg, _ = load_checkpoint_network(small_checkpoint)
    shutil.copytree(small_bundle, tmp_path / "bundle")
    scenes = synthetic_scenes(cfg.backbone.num_points, 6, seed=5)
    result = import_bundle(tmp_path / "bundle", scenes)
    assert result.config == cfg
    points, normals = _batch(synthetic_scenes(cfg.backbone.num_points, 3, seed=6))
    with torch.no_grad():
        want, want_idx, _ = original(points, normals)
        got, got_idx, _ = result.net(points, normals)
    assert torch.allclose(got, want, atol=1e-5)
    assert torch.equal(got_idx, want_idx)
    # The written checkpoint is an ordinary one: it exports again, with parity.
    path = write_checkpoint(result, tmp_path / "imported.pt")
    manifest = export_checkpoint(path, tmp_path / "again")
    assert manifest.parity.sample_indices_equal
    assert manifest.cup_radius_m == pytest.approx(0.012)


def test_a_manifest_that_does_not_describe_its_graph_is_refused(small_bundle, tmp_path):
    shutil.copytree(small_bundle, tmp_path / "bundle")
    path = tmp_path / "bundle" / MANIFEST_FILE
    manifest = json.loads(path.read_text())
    config = manifest["training_config"]
    config["classifier"]["hidden_widths"] = [24, 12]
    manifest["training_config_sha256"] = canonical_json_sha256(config)
    path.write_text(json.dumps(manifest))
    scenes = synthetic_scenes(config["backbone"]["num_points"], 2)
    with pytest.raises(ExportError, match=r"classifier\.hidden\.linears\.0\.weight"):
        import_bundle(tmp_path / "bundle", scenes)


def test_init_from_a_bundle_starts_the_run_at_the_bundled_network(small_checkpoint, small_bundle,
                                                                  tmp_path):
    original, cfg, _ = load_checkpoint_network(small_checkpoint)
    shutil.copytree(small_bundle, tmp_path / "bundle")
    run = cfg.model_copy(update={"data": cfg.data.model_copy(update={"kind": "procedural"}),
                                 "init_from": str(tmp_path / "bundle")})
    module = GraspTrainModule(run)
    copied = initialise_from(module, tmp_path / "bundle", run)
    assert copied == len(original.state_dict())
    points, normals = _batch(synthetic_scenes(cfg.backbone.num_points, 2, seed=9))
    module.eval()
    with torch.no_grad():
        assert torch.allclose(module.net(points, normals)[0], original(points, normals)[0],
                              atol=1e-5)
    # A run whose network is not the bundle's is refused rather than half-copied.
    other = run.model_copy(update={"classifier": run.classifier.model_copy(
        update={"hidden_widths": (24, 12)})})
    with pytest.raises(ValueError, match="differs from the bundle"):
        initialise_from(GraspTrainModule(other), tmp_path / "bundle", other)


def test_a_context_run_starts_from_a_bundle_without_the_context(small_checkpoint,
                                                               small_bundle, tmp_path):
    original, cfg, _ = load_checkpoint_network(small_checkpoint)
    shutil.copytree(small_bundle, tmp_path / "bundle")
    run = cfg.model_copy(update={
        "data": cfg.data.model_copy(update={"kind": "procedural"}),
        "backbone": cfg.backbone.model_copy(update={"context_features": True}),
        "init_from": str(tmp_path / "bundle")})
    module = GraspTrainModule(run)
    # Every tensor is copied, the stem's first one widened by zero context columns.
    assert initialise_from(module, tmp_path / "bundle", run) == len(original.state_dict())
    points, normals = _batch(synthetic_scenes(cfg.backbone.num_points, 2, seed=9))
    context = torch.randn(points.shape[0], points.shape[1], 8)
    module.eval()
    with torch.no_grad():
        got = module.net(points, normals, context)[0]
        assert torch.allclose(got, original(points, normals)[0], atol=1e-5)
    # The context columns are trainable: a step on them changes the output.
    stem = module.net.backbone.stem.linears[0].weight
    assert stem.shape[1] == 14 and torch.count_nonzero(stem[:, 6:]) == 0
    with torch.no_grad():
        stem[:, 6:] += 0.1
        assert not torch.allclose(module.net(points, normals, context)[0], got, atol=1e-5)


def test_cli_writes_a_checkpoint_and_names_what_went_wrong(small_bundle, tmp_path, capsys):
    shutil.copytree(small_bundle, tmp_path / "bundle")
    out = tmp_path / "ck" / "imported.pt"
    assert main(["--model", str(tmp_path / "bundle"), "--out", str(out),
                 "--calibration-scenes", "4", "--parity-scenes", "2"]) == 0
    assert "sampled points identical" in capsys.readouterr().out
    net, cfg, checkpoint = load_checkpoint_network(out)
    assert isinstance(cfg, TrainConfig)
    assert checkpoint["imported_from"]["parity_scenes"] == 2
    assert np.isfinite(checkpoint["imported_from"]["parity_max_abs_point_score_diff"])

    assert main(["--model", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x.pt")]) == 1
    assert "import failed, nothing written" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()


def test_a_bundle_exported_again_keeps_its_facts_sections_and_answers(small_bundle, tmp_path):
    shutil.copytree(small_bundle, tmp_path / "bundle")
    first = read_manifest(tmp_path / "bundle")
    card = tmp_path / "bundle" / "MODEL_CARD.md"
    extra = "## Field notes\n\nMeasured on the cell: fine.\n"
    text = card.read_text()
    card.write_text(text.replace("## Held-out metrics", extra + "\n## Held-out metrics"))
    scenes = synthetic_scenes(first.num_points, 6, seed=21)
    again = reexport_bundle(tmp_path / "bundle", tmp_path / "again", scenes[:4], scenes[4:],
                            "synthetic")
    for key in ("name", "metrics", "baseline_metrics", "training_config", "preprocess",
                "dataset_card_sha256", "cup_radius_m", "label_quality_threshold"):
        assert getattr(again, key) == getattr(first, key), key
    assert again.training["exported_again_from"].startswith(first.version)
    new_card = (tmp_path / "again" / "MODEL_CARD.md").read_text()
    assert new_card.index("## Training") < new_card.index("## Field notes") \
        < new_card.index("## Held-out metrics")
    assert "Measured on the cell: fine." in new_card and new_card.endswith("\n")
    old_session = load_bundle(tmp_path / "bundle").session
    new_session = load_bundle(tmp_path / "again").session
    for scene in synthetic_scenes(first.num_points, 3, seed=22):
        a = old_session.run(scene.points_m, scene.normals, None)
        b = new_session.run(scene.points_m, scene.normals, None)
        assert np.abs(a.point_scores - b.point_scores).max() < 1e-4
        assert np.array_equal(a.sample_indices, b.sample_indices)


def test_export_cli_refuses_to_overwrite_the_bundle_it_reads(small_bundle, tmp_path, capsys):
    shutil.copytree(small_bundle, tmp_path / "bundle")
    assert export_main(["--bundle", str(tmp_path / "bundle"), "--out",
                        str(tmp_path / "bundle")]) == 1
    assert "--out must differ from --bundle" in capsys.readouterr().err
