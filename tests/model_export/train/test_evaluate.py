import json
from pathlib import Path

import pytest

from model_export.evaluate import (
    evaluate_checkpoints,
    evaluate_network,
    load_module,
    rows_by_kind,
)
from model_export.evaluate_cli import main as evaluate_main
from model_export.train import train
from model_export.train_data import open_source


@pytest.fixture
def two_checkpoints(tiny_run):
    paths = []
    for sampler in ("selection", "chamfer"):
        cfg = tiny_run(sampler, name=sampler, sampler=sampler, steps=4, checkpoint_every=4,
                       eval_every=4, log_every=4)
        train(cfg)
        paths.append(Path(cfg.output_dir) / "last.pt")
    return paths


def test_evaluation_writes_every_row_and_report(two_checkpoints, tmp_path):
    out = tmp_path / "eval"
    report = evaluate_checkpoints(two_checkpoints, None, "test", out)
    rows = report["rows"]
    for name in ("selection/classifier", "selection/sampler", "selection/sampler-unique",
                 "selection/single_point",
                 "chamfer/classifier", "chamfer/sampler"):
        assert name in rows, name
    fair = [n for n in rows if "/sampler@" in n]
    assert len(fair) == 2
    u = int(fair[0].split("@")[1])
    assert all(rows[n]["unique_count"] <= u for n in fair)
    classifier = rows["selection/classifier"]
    for key in ("accuracy", "precision", "recall", "f1", "top1_distance_m", "top5_distance_m",
                "coverage", "unique", "mae_m", "pick_success_top1", "pick_success_any_of_3"):
        assert key in classifier, key
    assert classifier["top5_distance_m"] <= classifier["top1_distance_m"]
    assert 0.0 <= rows["selection/sampler"]["coverage"] <= 1.0
    assert rows["selection/sampler-unique"]["unique"] == 1.0
    for name in ("evaluation.json", "report.md", "precision_recall.png", "pick_success.png"):
        assert (out / name).is_file(), name
    assert "selection/sampler" in (out / "report.md").read_text()
    # Which checkpoint each row prefix stands for (names can repeat across runs).
    assert report["models"]["selection"]["checkpoint"] == str(two_checkpoints[0])
    assert f"`{two_checkpoints[1]}`" in (out / "report.md").read_text()
    beside = json.loads((two_checkpoints[0].parent / "evaluation.json").read_text())
    assert "selection/classifier" in beside["rows"]


def test_evaluate_cli_prints_the_table(two_checkpoints, tmp_path, capsys):
    assert evaluate_main(["--checkpoint", str(two_checkpoints[0]), "--split", "val",
                          "--out", str(tmp_path / "cli")]) == 0
    printed = capsys.readouterr().out
    assert "| selection/classifier |" in printed and "report.md" in printed


class _KindedScenes:
    """Procedural scenes labelled alternately as the data engine's two kinds."""

    def __init__(self, source):
        self.source, self.card = source, source.card

    def __len__(self):
        return len(self.source)

    def __getitem__(self, i):
        scene = self.source[i]
        scene.meta = {**scene.meta, "kind": "single" if i % 2 == 0 else "clutter"}
        return scene


def test_figures_by_scene_kind_partition_the_whole(two_checkpoints):
    module, cfg, _ = load_module(two_checkpoints[0])
    source = _KindedScenes(open_source(cfg, "test"))
    result = evaluate_network(module, cfg, source)
    assert set(result.by_kind) == {"single", "clutter"}
    parts = result.by_kind.values()
    total = result.classifier.counts
    assert sum(p.classifier.counts.total for p in parts) == total.total
    assert sum(p.classifier.counts.tp for p in parts) == total.tp
    assert sum(len(p.pr_scores) for p in parts) == len(result.pr_scores) > 0
    for key in ("pick_success_top1", "top1_distance_m"):
        values = sorted(v for p in parts for v in p.classifier.per_scene[key])
        assert values == sorted(result.classifier.per_scene[key])
    assert sum(len(p.sampler_scenes) for p in parts) == len(result.sampler_scenes)
    rows = rows_by_kind({"selection": result}, None)
    assert set(rows) == {"clutter", "single"} and "selection/sampler" in rows["single"]


def test_procedural_scenes_have_no_kind_rows(two_checkpoints, tmp_path):
    report = evaluate_checkpoints(two_checkpoints[:1], None, "test", tmp_path / "e")
    assert report["rows_by_kind"] == {}
