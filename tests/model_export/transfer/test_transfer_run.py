"""The transfer evaluation end to end, through ``suction-grasp evaluate --transfer``: the
bundled model served as the server serves it, on a few scenes of held-out meshes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from model_export.evaluate_cli import main
from model_export.transfer.segmentation import match_instances

pytestmark = pytest.mark.realdata


def test_match_instances_counts_matches_at_half_iou():
    truth = np.array([0] * 10 + [1] * 10 + [-1] * 5)
    # Instance 0 found whole; instance 1 split in two halves, each at IoU 0.5 (which
    # counts, once); a spurious instance on the support.
    predicted = np.array([3] * 10 + [4] * 5 + [5] * 5 + [6] * 5)
    num_true, num_pred, ious = match_instances(truth, predicted)
    assert (num_true, num_pred) == (2, 4)
    assert ious == [1.0, 0.5]


def test_transfer_command_writes_tables_of_judged_answers(mesh_dir, tmp_path, capsys):
    out = tmp_path / "transfer"
    code = main(["--transfer", "--scenes-single", "1", "--scenes-clutter", "1",
                 "--sensor", "second", "--real-frames", "none", "--no-segmentation",
                 "--meshes", str(mesh_dir), "--out", str(out)])
    assert code == 0
    report = json.loads((out / "transfer.json").read_text())
    assert report["held_out_objects"] and report["split_seed"] == 7
    records = report["synthetic_records"]
    assert {(r["kind"], r["policy"]) for r in records} == {
        (k, p) for k in ("single", "clutter") for p in ("learned", "analytic")}
    for r in records:
        assert set(r["objects"]) <= set(report["held_out_objects"])
        assert r["sensor_preset"] == "structured_light_1032x772"
        assert len(r["success"]) == r["num_grasps"] <= 5
    rows = {(r["kind"], r["policy"]): r for r in report["synthetic_rows"]}
    single = rows[("single", "learned")]
    assert single["scenes"] == 1 and single["top1_success"] in (0.0, 1.0)
    assert sum(single["top1_failures"].values()) == 1 - single["top1_success"]
    assert "| second | single | learned | 1 |" in (out / "transfer.md").read_text()
    assert "held-out real meshes" in capsys.readouterr().out


def test_the_same_seed_gives_the_same_scenes_and_answers(mesh_dir, tmp_path):
    reports = []
    for name in ("a", "b"):
        out = tmp_path / name
        main(["--transfer", "--scenes-single", "1", "--scenes-clutter", "0",
              "--policies", "analytic", "--real-frames", "none", "--no-segmentation",
              "--meshes", str(mesh_dir), "--out", str(out)])
        reports.append(json.loads((out / "transfer.json").read_text())["synthetic_records"])
    for r in reports[0]:
        r.pop("total_ms")
    for r in reports[1]:
        r.pop("total_ms")
    assert reports[0] == reports[1]
