"""What recording answers for feedback costs ``/v1/predict``: p50 with it on and off.

    .venv/bin/python benchmarks/bench_feedback.py                 # bundled model, 640 x 480
    .venv/bin/python benchmarks/bench_feedback.py --requests 200 --frames all

Runs the real app in-process (``TestClient``: body parsing, decode, predict, response
JSON; no socket) once per mode on the same 640 x 480 PNG frame, alternating request by request
(off, on, off, on, ...) so that drift of a shared machine falls on both alike, with the
embedded SQLite database in a temporary data directory. Prints the p50 / p99 of the
client-side time and of the server's ``timings_ms.total`` per mode, and the difference.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
from PIL import Image

REPO_ROOT = Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(REPO_ROOT))

from service.api.app import create_app  # noqa: E402
from service.geometry.camera import CameraIntrinsics  # noqa: E402
from service.geometry.synthetic import box_and_cylinder_scene, look_at, render_depth  # noqa: E402
from service.models import bundled_model_dir  # noqa: E402
from service.settings import Settings  # noqa: E402

INTRINSICS = CameraIntrinsics(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480)
WARMUP = 5


def request_body() -> dict:
    T_base_cam = look_at(np.array([0.05, -0.35, 0.75]), np.zeros(3))
    depth_m = render_depth(box_and_cylinder_scene(), INTRINSICS, T_base_cam)
    depth_mm = np.where(np.isfinite(depth_m), np.round(depth_m * 1000), 0).astype(np.uint16)
    buffer = io.BytesIO()
    Image.fromarray(depth_mm).save(buffer, format="PNG", compress_level=1)
    i = INTRINSICS
    return {"depth": {"encoding": "png", "data": base64.b64encode(buffer.getvalue()).decode()},
            "intrinsics": {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy, "width": i.width,
                           "height": i.height},
            "camera_to_base": T_base_cam.tolist(), "top_k": 10}


def request_path_cost(answer: dict, body: dict, count: int = 500) -> dict:
    """What ``/v1/predict`` itself spends on recording (the queue insert), and the
    background writer's time per answer, on a temporary SQLite database."""
    from service import schemas
    from service.feedback.database import make_engine
    from service.feedback.recorder import AnswerRecorder
    from service.feedback.store import FeedbackStore

    response = schemas.PredictResponse.model_validate(answer)
    options = schemas.PredictOptions.model_validate(
        {k: v for k, v in body.items() if k != "depth"})
    with tempfile.TemporaryDirectory() as tmp:
        store = FeedbackStore(make_engine(f"sqlite:///{tmp}/db.sqlite3"))
        store.migrate()
        recorder = AnswerRecorder(store, frames=None, hold=None, mode="off",
                                  max_pending=count + 1, retry_s=1.0)
        submit_us = []
        for i in range(count):
            copy = response.model_copy(update={"request_id": f"bench-{i}"})
            started = time.perf_counter()
            recorder.submit(copy, options)
            submit_us.append((time.perf_counter() - started) * 1e6)
        started = time.perf_counter()
        recorder.start()
        recorder.close(timeout_s=120.0)
        writer_s = time.perf_counter() - started
        store.close()
    return {"submit_p50_us": float(np.median(submit_us)),
            "submit_p99_us": float(np.percentile(submit_us, 99)),
            "writer_ms_per_answer": writer_s * 1000 / count, "answers": count}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--requests", type=int, default=100, help="per mode (default 100)")
    parser.add_argument("--frames", choices=["off", "failures", "all"], default="off",
                        help="record_frames while recording is on (default off)")
    parser.add_argument("--policy", choices=["learned", "analytic"], default="learned")
    parser.add_argument("--json", help="write the figures here")
    args = parser.parse_args()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient

    body = request_body()
    body["policy"] = args.policy
    modes = {"off": {"record_answers": False},
             "on": {"record_answers": True, "record_frames": args.frames}}
    client_ms: dict[str, list[float]] = {m: [] for m in modes}
    server_ms: dict[str, list[float]] = {m: [] for m in modes}
    with tempfile.TemporaryDirectory() as tmp:
        clients = {}
        for mode, changes in modes.items():
            settings = Settings(data_dir=Path(tmp) / mode, model_dir=bundled_model_dir(),
                                **changes)
            clients[mode] = TestClient(create_app(settings)).__enter__()
        try:
            for client in clients.values():
                for _ in range(WARMUP):
                    client.post("/v1/predict", json=body).raise_for_status()
            for _ in range(args.requests):
                for mode, client in clients.items():
                    started = time.perf_counter()
                    response = client.post("/v1/predict", json=body)
                    client_ms[mode].append((time.perf_counter() - started) * 1000)
                    response.raise_for_status()
                    server_ms[mode].append(response.json()["timings_ms"]["total"])
            recorded = clients["on"].get("/metrics").text
        finally:
            for client in clients.values():
                client.__exit__(None, None, None)
    figures = {mode: {"client_p50_ms": float(np.median(client_ms[mode])),
                      "client_p99_ms": float(np.percentile(client_ms[mode], 99)),
                      "server_p50_ms": float(np.median(server_ms[mode])),
                      "requests": len(client_ms[mode])} for mode in modes}
    for mode, f in figures.items():
        print(f"recording {mode:>3}: client p50 {f['client_p50_ms']:6.1f} ms, p99 "
              f"{f['client_p99_ms']:6.1f} ms; server total p50 {f['server_p50_ms']:6.1f} ms "
              f"({f['requests']} requests)")
    delta = figures["on"]["client_p50_ms"] - figures["off"]["client_p50_ms"]
    figures["request_path"] = request_path_cost(response.json(), body)
    print(f"p50 difference (on - off): {delta:+.2f} ms; frames {args.frames}; "
          f"policy {args.policy}")
    cost = figures["request_path"]
    print(f"on the request path: submit p50 {cost['submit_p50_us']:.1f} us, p99 "
          f"{cost['submit_p99_us']:.1f} us; background writer {cost['writer_ms_per_answer']:.2f} "
          f"ms per answer ({cost['answers']} answers)")
    written = [line for line in recorded.splitlines()
               if line.startswith("suction_grasp_answers_recorded_total")]
    print(written[0] if written else "no answers recorded?")
    if args.json:
        Path(args.json).write_text(json.dumps({"figures": figures, "delta_p50_ms": delta},
                                              indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
