"""After start-up, a caller's first request compiles nothing: the app's lifespan warms
the PNG reader and the predictor warms every compiled loop its policies use. Checked in
a fresh process (in this one, earlier tests have compiled the loops already)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[3]

SCRIPT = r"""
import base64, io, json, sys
import numpy as np
from fastapi.testclient import TestClient
from numba.core.registry import CPUDispatcher
from PIL import Image
from service.api import create_app
from service.geometry.camera import CameraIntrinsics
from service.geometry.synthetic import box_and_cylinder_scene, look_at, render_depth
from service.models import BUNDLED_MODEL_DIR
from service.settings import Settings

def compiled_versions():
    out = {}
    for name, module in list(sys.modules.items()):
        if name.startswith("service."):
            for attr, value in vars(module).items():
                if isinstance(value, CPUDispatcher):
                    out[f"{name}.{attr}"] = len(value.signatures)
    return out

intr = CameraIntrinsics(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480)
T = look_at(np.array([0.05, -0.35, 0.6]), np.zeros(3))
depth = render_depth(box_and_cylinder_scene(), intr, T)
mm = np.nan_to_num(depth * 1000.0).astype(np.uint16)
buffer = io.BytesIO()
Image.fromarray(mm).save(buffer, format="PNG")
with TestClient(create_app(Settings(model_dir=BUNDLED_MODEL_DIR, record_answers=False))) as client:
    before = compiled_versions()
    statuses = []
    for policy in ("learned", "analytic"):
        body = {"depth": {"encoding": "png", "data": base64.b64encode(buffer.getvalue()).decode()},
                "intrinsics": {"fx": 615.0, "fy": 615.0, "cx": 319.5, "cy": 239.5,
                               "width": 640, "height": 480},
                "camera_to_base": T.tolist(), "policy": policy}
        statuses.append(client.post("/v1/predict", json=body).status_code)
    after = compiled_versions()
print(json.dumps({"statuses": statuses, "kernels": len(before),
                  "new": {k: after[k] for k in after if after[k] != before.get(k, 0)}}))
"""


def test_the_first_requests_compile_nothing() -> None:
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    run = subprocess.run([sys.executable, "-c", SCRIPT], cwd=REPO_ROOT, env=env,
                         capture_output=True, text=True, timeout=300, check=False)
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result["statuses"] == [200, 200]
    assert result["kernels"] >= 10  # the loops were there to be counted
    assert result["new"] == {}
