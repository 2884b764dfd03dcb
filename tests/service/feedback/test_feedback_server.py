"""Feedback through real ``suction-grasp serve`` processes: nothing acknowledged is lost.

The service is started as its own process (``python -m service.cli serve``), fed a
stream of feedback from several threads, killed with SIGKILL in the middle of it,
and started again on the same database: every feedback that got a 2xx must be there,
with its outcome. Run on the embedded SQLite and on a real PostgreSQL server.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from service.geometry.camera import CameraIntrinsics
from service.geometry.synthetic import box_and_cylinder_scene, look_at, render_depth

pytestmark = pytest.mark.slow

REPO_ROOT = Path(__file__).resolve().parents[3]
START_TIMEOUT_S = 90.0
INTRINSICS = CameraIntrinsics(fx=120.0, fy=120.0, cx=79.5, cy=59.5, width=160, height=120)
PREDICTIONS = 30
TOP_K = 10
#: Feedback acknowledged before the kill, at least.
ACKED_BEFORE_KILL = 60
SENDERS = 4


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _predict_body() -> dict:
    import base64
    import io

    from PIL import Image

    T_base_cam = look_at(np.array([0.0, -0.3, 0.7]), np.zeros(3))
    depth_m = render_depth(box_and_cylinder_scene(), INTRINSICS, T_base_cam)
    depth_mm = np.where(np.isfinite(depth_m), np.round(depth_m * 1000), 0).astype(np.uint16)
    buffer = io.BytesIO()
    Image.fromarray(depth_mm).save(buffer, format="PNG")
    i = INTRINSICS
    return {
        "depth": {"encoding": "png", "data": base64.b64encode(buffer.getvalue()).decode()},
        "intrinsics": {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy, "width": i.width,
                       "height": i.height},
        "camera_to_base": T_base_cam.tolist(), "top_k": TOP_K, "policy": "analytic",
    }


class ServeProcess:
    """``python -m service.cli serve`` on a free loopback port."""

    def __init__(self, env: dict[str, str], log: Path) -> None:
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self._log = open(log, "ab")  # noqa: SIM115 - closed in stop()
        self.process = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1",
             "--port", str(self.port), "--no-bundled-model", "--log-format", "text"],
            cwd=REPO_ROOT, env=env, stdout=self._log, stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            assert self.process.poll() is None, f"serve exited; see {log}"
            try:
                if httpx.get(f"{self.url}/readyz", timeout=1.0).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "serve did not become ready"
            time.sleep(0.2)

    def kill(self) -> None:
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(10)
        self._log.close()

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(30)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(10)
        self._log.close()


def _env(data_dir: Path, database_url: str | None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SUCTION_GRASP_")}
    env.update(SUCTION_GRASP_DATA_DIR=str(data_dir), SUCTION_GRASP_MAX_INFLIGHT="1",
               SUCTION_GRASP_LOG_LEVEL="WARNING", OMP_NUM_THREADS="1")
    if database_url is not None:
        env["SUCTION_GRASP_DATABASE_URL"] = database_url
    return env


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_kill_9_during_a_feedback_stream_loses_nothing_acknowledged(backend, tmp_path,
                                                                    request):
    url = None if backend == "sqlite" else request.getfixturevalue("postgres_url")
    env = _env(tmp_path / "data", url)
    server = ServeProcess(env, tmp_path / "serve.log")
    try:
        body = _predict_body()
        with httpx.Client(base_url=server.url, timeout=30.0) as client:
            pairs = []
            for _ in range(PREDICTIONS):
                answer = client.post("/v1/predict", json=body)
                assert answer.status_code == 200, answer.text
                pairs += [(answer.json()["request_id"], g["rank"])
                          for g in answer.json()["grasps"]]
        assert len(pairs) >= ACKED_BEFORE_KILL * 2, len(pairs)

        acked: dict[tuple[str, int], str] = {}
        sent = [0]
        lock = threading.Lock()
        enough = threading.Event()

        def send(share: list[tuple[str, int]]) -> None:
            with httpx.Client(base_url=server.url, timeout=10.0) as client:
                for request_id, rank in share:
                    outcome = "success" if (rank + len(request_id)) % 3 else "failure"
                    with lock:
                        sent[0] += 1
                    try:
                        response = client.post("/v1/feedback", json={
                            "request_id": request_id, "rank": rank, "outcome": outcome})
                    except httpx.TransportError:
                        return  # the server is gone
                    if response.is_success:
                        with lock:
                            acked[(request_id, rank)] = outcome
                            if len(acked) >= ACKED_BEFORE_KILL:
                                enough.set()

        threads = [threading.Thread(target=send, args=(pairs[k::SENDERS],))
                   for k in range(SENDERS)]
        for thread in threads:
            thread.start()
        assert enough.wait(60), "feedback did not flow"
        server.kill()
        for thread in threads:
            thread.join(30)
        with lock:
            acknowledged = dict(acked)
            attempted = sent[0]
        assert attempted < len(pairs), "the stream finished before the kill"

        server = ServeProcess(env, tmp_path / "serve.log")
        with httpx.Client(base_url=server.url, timeout=30.0) as client:
            recorded: dict[tuple[str, int], str] = {}
            for request_id in {p[0] for p in pairs}:
                answer = client.get(f"/v1/requests/{request_id}")
                assert answer.status_code == 200, answer.text
                for item in answer.json()["feedback"]:
                    recorded[(request_id, item["rank"])] = item["outcome"]
            stats = client.get("/v1/feedback/stats").json()
        missing = {k: v for k, v in acknowledged.items() if recorded.get(k) != v}
        print(f"\n{backend}: {len(pairs)} grasps, {attempted} feedback sent, "
              f"{len(acknowledged)} acknowledged before kill -9, {len(recorded)} recorded "
              f"after restart, {len(missing)} acknowledged ones missing")
        assert not missing
        # Unacknowledged calls that were in flight may or may not have committed.
        assert len(acknowledged) <= len(recorded) <= attempted
        assert stats["total"] == len(recorded)
    finally:
        server.stop()
