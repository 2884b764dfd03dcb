"""Serving a learned model never imports torch (nor the training package)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[3]
SUBPROCESS_TIMEOUT_S = 120

_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    from service.geometry.camera import CameraIntrinsics
    from service.geometry.synthetic import box_and_cylinder_scene, look_at, render_depth
    from service.inference.manifest import load_bundle
    from service.policies.learned import LearnedPolicy
    from service.predictor import Predictor
    from service.types import PredictParams

    policy = LearnedPolicy(load_bundle(sys.argv[1]))
    K = CameraIntrinsics(fx=300.0, fy=300.0, cx=159.5, cy=119.5, width=320, height=240)
    T = look_at(np.array([0.05, -0.35, 0.6]), np.zeros(3))
    depth = render_depth(box_and_cylinder_scene(), K, T)
    prediction = Predictor({"learned": policy}, "learned").predict(depth, K, T, PredictParams())
    heavy = sorted(m for m in sys.modules
                   if m.split(".")[0] in ("torch", "model_export", "onnx", "onnxscript"))
    print(json.dumps({"grasps": len(prediction.grasps), "heavy": heavy}))
""")


def test_learned_predict_runs_without_torch(bundle_dir):
    result = subprocess.run(
        [sys.executable, "-c", _SCRIPT, str(bundle_dir)], cwd=REPO_ROOT, capture_output=True,
        text=True, timeout=SUBPROCESS_TIMEOUT_S, check=False,
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["grasps"] > 0
    assert report["heavy"] == []
