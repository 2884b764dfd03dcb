"""Train and evaluate on a tiny dataset written by the data engine (``synth``), with the
analytic policy evaluated on the same scenes."""

from pathlib import Path

import numpy as np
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
    analytic = rows["analytic"]
    assert 0.0 <= analytic["average_precision"] <= 1.0
    assert 0.0 <= analytic["best_f1"] <= 1.0 and "f1" in analytic and "precision" in analytic
    # Every scene of this dataset is a single object: its kind's rows are the whole's.
    single = report["rows_by_kind"]["single"]
    assert set(report["rows_by_kind"]) == {"single"}
    assert single["tiny/classifier"]["scenes"] == rows["tiny/classifier"]["scenes"]
    assert single["analytic"]["pick_success_top1"] == rows["analytic"]["pick_success_top1"]


def test_analytic_point_scores_agree_with_the_policy_on_its_candidates(tiny_dataset):
    """Scoring every point gives each of the policy's own candidates the score the
    policy gave it (contacts are scored independently), and -1 only where it scores
    nothing."""
    from model_export.dataset.loader import ShardDataset
    from model_export.evaluate import analytic_point_scores, record_cloud
    from service.policies.analytic import AnalyticPolicy

    source = ShardDataset(tiny_dataset, "train")
    policy = AnalyticPolicy()
    checked = 0
    for i in range(len(source)):
        cloud = record_cloud(source[i])
        every = analytic_point_scores(policy, cloud)
        cands = policy.candidates(cloud)
        assert every.shape == (len(cloud),)
        assert np.allclose(every[cands.indices], cands.scores, atol=1e-5)
        assert set(np.flatnonzero(every >= 0)) >= set(cands.indices.tolist())
        checked += len(cands.indices)
    assert checked > 0
