"""A small in-memory stand-in for the grasp service, for ``httpx.MockTransport``.

It validates each predict body with the real wire schema, decodes the depth the way
the client encoded it, and answers grasps at the valid pixels of a coarse grid
(back-projected with the request's intrinsics and ``camera_to_base``), honouring
``top_k`` and ``exclude``. Scores fall with rank so the order is checkable.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import httpx
import numpy as np

from clients._core import decode_depth
from service.schemas import PredictRequest

GRID_STEP_PX = 4
MODEL = {"name": "fake", "version": "0.0.1", "sha256": "0" * 64}


def grasp_json(rank: int, score: float, position, pixel, approach=(0.0, 0.0, 1.0)) -> dict:
    approach = [float(a) for a in approach]
    return {
        "rank": rank,
        "score": score,
        "position": [float(p) for p in position],
        "approach": approach,
        "normal": [-a for a in approach],
        "quaternion": [0.0, 0.0, 0.0, 1.0],
        "pixel": [float(p) for p in pixel],
    }


def predict_json(grasps: list[dict], *, frame: str = "camera", request_id: str = "req-1",
                 **extra) -> dict:
    body = {"grasps": grasps, "frame": frame, "model": MODEL, "request_id": request_id,
            "timings_ms": {"decode": 1.0, "total": 4.5}, "policy": "analytic"}
    body.update(extra)
    return body


def error_json(code: str, message: str, request_id: str = "req-err") -> dict:
    return {"error": {"code": code, "message": message, "request_id": request_id}}


@dataclass
class FakeGraspServer:
    """Callable handler for ``httpx.MockTransport``; records every request it saw."""

    requests: list[httpx.Request] = field(default_factory=list)
    bodies: list[PredictRequest] = field(default_factory=list)

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        rid = request.headers.get("X-Request-ID", f"fake-{len(self.requests)}")
        if request.url.path == "/healthz":
            return httpx.Response(200, json={"status": "ok"})
        if request.url.path == "/readyz":
            return httpx.Response(200, json={"status": "ready"})
        if request.url.path != "/v1/predict":
            return httpx.Response(404, json=error_json("not_found", request.url.path, rid))
        body = PredictRequest.model_validate(json.loads(request.content))
        self.bodies.append(body)
        return httpx.Response(200, json=self.predict(body, rid), headers={"X-Request-ID": rid})

    def predict(self, body: PredictRequest, request_id: str) -> dict:
        depth = decode_depth(body.depth)
        depth_m = depth.astype(np.float64) * (body.depth.scale if depth.dtype.kind in "iu" else 1)
        k = body.intrinsics
        T = np.asarray(body.camera_to_base, dtype=np.float64)
        identity = np.allclose(T, np.eye(4))
        candidates = []
        for v in range(GRID_STEP_PX // 2, depth.shape[0], GRID_STEP_PX):
            for u in range(GRID_STEP_PX // 2, depth.shape[1], GRID_STEP_PX):
                z = depth_m[v, u]
                if not np.isfinite(z) or z <= 0:
                    continue
                y = (v - k.cy) / k.fy * z
                x = (u - k.cx - k.skew * (v - k.cy) / k.fy) / k.fx * z
                p = T @ np.array([x, y, z, 1.0])
                if any(np.linalg.norm(p[:3] - np.asarray(e.position)) < e.radius
                       for e in body.exclude):
                    continue
                candidates.append((p[:3], (u, v), T[:3, :3] @ np.array([0.0, 0.0, 1.0])))
        grasps = [
            grasp_json(rank, 1.0 - rank / (len(candidates) + 1), p, px, a)
            for rank, (p, px, a) in enumerate(candidates[: body.top_k])
        ]
        return predict_json(grasps, frame="camera" if identity else "base",
                            request_id=request_id, num_points=len(candidates),
                            some_future_field={"nested": True})


def intrinsics_for(width: int, height: int) -> dict:
    return {"fx": 50.0, "fy": 50.0, "cx": (width - 1) / 2, "cy": (height - 1) / 2,
            "width": width, "height": height}
