import json
from pathlib import Path

import pytest

from model_export.evaluate import evaluate_checkpoints
from model_export.evaluate_cli import main as evaluate_main
from model_export.train import train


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
