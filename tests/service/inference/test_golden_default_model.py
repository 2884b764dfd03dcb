"""The bundled default model's top-1 grasp on a fixed synthetic scene stays where it is.

The golden file records the model's sha256 with the answer. Replacing the model (a new
export) changes the sha256 and fails this test on purpose: look at the new answer, then
regenerate deliberately with ``UPDATE_GOLDEN=1``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from service.geometry.camera import CameraIntrinsics
from service.geometry.synthetic import box_and_cylinder_scene, look_at, render_depth
from service.inference.manifest import load_bundle
from service.models import bundled_model_dir
from service.policies.learned import LearnedPolicy
from service.predictor import Predictor
from service.types import PredictParams

GOLDEN = Path(__file__).with_name("golden") / "default_model_top1.json"
INTRINSICS = CameraIntrinsics(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480)
EYE_M = (0.05, -0.35, 0.60)
TOP_K = 5
#: The answer may move by rounding only: sub-millimetre, and a hair of score.
POSITION_TOLERANCE_M = 5e-4
SCORE_TOLERANCE = 1e-3


def _answer(model_dir: Path) -> dict:
    policy = LearnedPolicy(load_bundle(model_dir))
    T_base_cam = look_at(np.array(EYE_M), np.zeros(3))
    depth_m = render_depth(box_and_cylinder_scene(), INTRINSICS, T_base_cam)
    prediction = Predictor({"learned": policy}, "learned").predict(
        depth_m, INTRINSICS, T_base_cam, PredictParams(top_k=TOP_K))
    top = prediction.grasps[0]
    return {
        "model": {"name": policy.identity.name, "version": policy.identity.version,
                  "sha256": policy.identity.sha256},
        "scene": "box_and_cylinder_scene", "eye_m": list(EYE_M), "top_k": TOP_K,
        "top1": {"position_m": top.position_m.round(6).tolist(),
                 "approach": top.approach.round(6).tolist(),
                 "pixel_uv": top.pixel_uv.round(2).tolist(), "score": round(top.score, 6)},
        "num_grasps": len(prediction.grasps),
    }


def test_default_model_top1_grasp_is_unchanged():
    model_dir = bundled_model_dir()
    if model_dir is None:
        pytest.skip("no bundled default model in service/models/default yet "
                    "(export a trained checkpoint there with `suction-grasp export`)")
    answer = _answer(model_dir)
    if os.environ.get("UPDATE_GOLDEN") == "1":
        GOLDEN.parent.mkdir(parents=True, exist_ok=True)
        GOLDEN.write_text(json.dumps(answer, indent=2) + "\n")
    if not GOLDEN.is_file():
        pytest.fail(f"{GOLDEN} is missing: run with UPDATE_GOLDEN=1 to record the answer")
    golden = json.loads(GOLDEN.read_text())
    assert answer["model"]["sha256"] == golden["model"]["sha256"], (
        "the bundled model changed; check its answer and regenerate with UPDATE_GOLDEN=1")
    np.testing.assert_allclose(answer["top1"]["position_m"], golden["top1"]["position_m"],
                               atol=POSITION_TOLERANCE_M)
    np.testing.assert_allclose(answer["top1"]["pixel_uv"], golden["top1"]["pixel_uv"], atol=0.5)
    assert answer["top1"]["score"] == pytest.approx(golden["top1"]["score"], abs=SCORE_TOLERANCE)
