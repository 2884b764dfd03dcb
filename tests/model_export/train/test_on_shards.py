"""Train and evaluate on a tiny dataset written by the data engine (``synth``), with the
analytic policy evaluated on the same scenes."""

from pathlib import Path

import pytest

from model_export.evaluate import evaluate_checkpoints
from model_export.objects.meshes import DEFAULT_MESH_DIR
from model_export.synth_cli import main as synth_main
from model_export.train import train

pytestmark = [pytest.mark.slow, pytest.mark.realdata]


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    if not DEFAULT_MESH_DIR.is_dir():
        pytest.skip(f"shared meshes not found at {DEFAULT_MESH_DIR} (../shared/data/meshes)")
    root = tmp_path_factory.mktemp("shards")
    assert synth_main(["--out", str(root), "--scenes", "10", "--seed", "1", "--points", "256",
                       "--kind", "single", "--image-width", "160", "--no-progress"]) == 0
    return root


def test_train_and_evaluate_on_data_engine_shards(tiny_dataset, tiny_run, tmp_path):
    cfg = tiny_run(steps=3, checkpoint_every=3, eval_every=3, log_every=3,
                   **{"data.kind": "shards", "data.root": str(tiny_dataset),
                      "data.val_split": "train"})
    result = train(cfg)
    assert result.step == 3 and result.last_checkpoint is not None
    report = evaluate_checkpoints([result.last_checkpoint], str(tiny_dataset), "train",
                                  tmp_path / "eval")
    rows = report["rows"]
    assert "analytic" in rows and "tiny/sampler" in rows
    assert 0.0 <= rows["analytic"]["pick_success_top1"] <= 1.0
    assert rows["analytic"]["scenes"] == rows["tiny/classifier"]["scenes"] > 0
    assert (Path(tmp_path) / "eval" / "report.md").is_file()
