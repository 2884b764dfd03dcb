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
        assert 0.0 < r["depth_coverage"] <= 1.0
    rows = {(r["kind"], r["policy"]): r for r in report["synthetic_rows"]}
    single = rows[("single", "learned")]
    assert single["scenes"] == 1 and single["top1_success"] in (0.0, 1.0)
    assert sum(single["top1_failures"].values()) == 1 - single["top1_success"]
    assert "| second | single | learned | 1 |" in (out / "transfer.md").read_text()
    assert "held-out real meshes" in capsys.readouterr().out
    summary = json.loads((out / "transfer-summary.json").read_text())
    assert "synthetic_records" not in summary
    assert summary["synthetic_rows"] == report["synthetic_rows"]
    # A later run compared with this one as its baseline.
    again = tmp_path / "again"
    assert main(["--transfer", "--scenes-single", "1", "--scenes-clutter", "0",
                 "--real-frames", "none", "--no-segmentation", "--meshes", str(mesh_dir),
                 "--baseline", str(out / "transfer-summary.json"), "--out", str(again)]) == 0
    comparison = (again / "comparison.md").read_text()
    assert "| single object, top-1 success |" in comparison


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


def _record(kind: str, policy: str, success: list[bool]) -> dict:
    n = len(success)
    return {"sensor": "second", "kind": kind, "policy": policy, "num_grasps": n,
            "success": success, "causes": ["" if s else "seal" for s in success],
            "instance": [0] * n, "near_edge": [False] * n, "angle_error_deg": [3.0] * n,
            "seal": [0.9] * n, "wrench": [0.9] * n, "total_ms": 50.0, "objects": ["o"]}


def test_comparison_table_sets_each_policy_before_beside_after():
    from model_export.transfer.report import comparison_table, real_rows, synthetic_rows

    def report(learned_single: list[bool]) -> dict:
        records = [_record("single", "learned", learned_single),
                   _record("clutter", "learned", [False, False, True]),
                   _record("single", "analytic", [False]),
                   _record("clutter", "analytic", [])]
        frames = [{"policy": p, "num_grasps": 1, "on_object": [True], "top5_off_object": 0}
                  for p in ("learned", "analytic")]
        return {"synthetic_rows": synthetic_rows(records), "real_rows": real_rows(frames)}

    table = comparison_table(report([False, True]), report([True]))
    lines = {line.split(" | ")[0].lstrip("| "): line for line in table.splitlines()}
    assert lines["single object, top-1 success"].endswith("| 0.0 % | 100.0 % | 0.0 % | 0.0 % |")
    assert "| 100.0 % | 100.0 % |" in lines["single object, success within 3"]
    assert lines["clutter, success within 3"].endswith("| 100.0 % | 100.0 % | 0.0 % | 0.0 % |")
    assert "| 100.0 % (1) |" in lines["real frames, top-1 on an object (1 frames)"]


def test_breakdown_splits_by_the_answers_confidence_and_the_objects_depth():
    from model_export.transfer.report import breakdown_rows, breakdown_table
    from service.predictor import LOW_CONFIDENCE_SCORE

    def scene(success: list[bool], best: float, coverage: float) -> dict:
        r = _record("single", "learned", success)
        r.update(scores=[best] * len(success), depth_coverage=coverage)
        return r

    high, low = LOW_CONFIDENCE_SCORE + 0.1, LOW_CONFIDENCE_SCORE - 0.1
    records = [scene([True], high, 0.9), scene([False, True], high, 0.8),
               scene([False], low, 0.2), scene([], low, 0.1)]
    rows = {r["part"]: r for r in breakdown_rows(records)}
    assert set(rows) == {"confident", "warned", "seen", "mostly unseen"}
    assert rows["confident"]["scenes"] == 2 and rows["confident"]["share"] == 0.5
    assert rows["confident"]["top1_success"] == 0.5
    assert rows["confident"]["success_within_3"] == 1.0
    # No grasp at all is a warned answer, and a failure.
    assert rows["warned"]["scenes"] == 2 and rows["warned"]["top1_success"] == 0.0
    assert rows["seen"]["scenes"] == 2 and rows["mostly unseen"]["success_within_3"] == 0.0
    clutter = _record("clutter", "learned", [True])
    clutter.update(scores=[high], depth_coverage=0.1)
    parts = {(r["kind"], r["part"]) for r in breakdown_rows([clutter])}
    assert parts == {("clutter", "confident")}  # coverage splits single objects only
    assert "| 2 (50.0 %) | 50.0 % | 100.0 % |" in breakdown_table(breakdown_rows(records))
