"""The client against the real app, in process: no sockets, the lifespan run.

The sync client talks to the app through a small ASGI-to-sync bridge (the app runs on
an anyio event loop in a background thread); the async client through
``httpx.ASGITransport``. The scene is a box on a table under a camera looking
straight down, so where grasps may land is known in closed form.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import threading
from collections.abc import Iterator

import anyio.from_thread
import httpx
import numpy as np
import pytest
from PIL import Image

pytest.importorskip("fastapi")

from clients import (
    NO_RETRIES,
    APIConnectionError,
    AsyncGraspClient,
    GraspClient,
    RetryPolicy,
    ValidationError,
    cli,
    pick_with_fallback,
)
from clients.intrinsics import from_matrix
from service.api.app import create_app
from service.settings import Settings

WIDTH, HEIGHT = 160, 120
FOCAL_PX = 150.0
CAMERA_HEIGHT_M = 1.0
BOX_TOP_M = 0.12
BOX_HALF_SIDE_M = 0.08
#: Tolerance of a grasp's height over the table or the box top (noise-free depth).
SURFACE_TOL_M = 0.01
TOP_K = 5
LOOPBACK = "127.0.0.1"
SERVER_START_TIMEOUT_S = 20.0


def _scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth (H, W) uint16 mm, K (3, 3) and T_base_cam of a box on a table, seen from above."""
    K = np.array([[FOCAL_PX, 0, (WIDTH - 1) / 2], [0, FOCAL_PX, (HEIGHT - 1) / 2], [0, 0, 1]])
    # Camera 1 m above the table origin, optical axis straight down, image +x = base +x.
    T_base_cam = np.eye(4)
    T_base_cam[:3, :3] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]
    T_base_cam[:3, 3] = [0, 0, CAMERA_HEIGHT_M]
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    depth_m = np.full((HEIGHT, WIDTH), CAMERA_HEIGHT_M)
    top_z_cam = CAMERA_HEIGHT_M - BOX_TOP_M
    x = (u - K[0, 2]) / FOCAL_PX * top_z_cam
    y = (v - K[1, 2]) / FOCAL_PX * top_z_cam
    on_box = (np.abs(x) <= BOX_HALF_SIDE_M) & (np.abs(y) <= BOX_HALF_SIDE_M)
    depth_m[on_box] = top_z_cam
    return np.rint(depth_m * 1000).astype(np.uint16), K, T_base_cam


DEPTH_MM, K, T_BASE_CAM = _scene()
INTRINSICS = from_matrix(K, WIDTH, HEIGHT)


class SyncASGIBridge(httpx.BaseTransport):
    """Serves a sync httpx client from an ASGI app running on a background event loop.

    Entering runs the app's lifespan (models loaded, as in production); closing ends it.
    """

    def __init__(self, app) -> None:
        self._app = app
        self._stack = contextlib.ExitStack()
        self._portal = self._stack.enter_context(anyio.from_thread.start_blocking_portal())
        self._stack.enter_context(
            self._portal.wrap_async_context_manager(app.router.lifespan_context(app)))
        self._asgi = httpx.ASGITransport(app)

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        content = request.read()

        async def forward() -> tuple[int, list[tuple[bytes, bytes]], bytes]:
            inner = httpx.Request(request.method, request.url, headers=request.headers,
                                  content=content)
            response = await self._asgi.handle_async_request(inner)
            body = await response.aread()
            return response.status_code, response.headers.raw, body

        status, headers, body = self._portal.call(forward)
        return httpx.Response(status, headers=headers, content=body, request=request)

    def close(self) -> None:
        self._stack.close()


@pytest.fixture(scope="module")
def app():
    return create_app(Settings())


@pytest.fixture(scope="module")
def bridge(app) -> Iterator[SyncASGIBridge]:
    transport = SyncASGIBridge(app)
    yield transport
    transport.close()


class Borrowed(httpx.BaseTransport):
    """A view of the module's bridge that a client may close without ending the app."""

    def __init__(self, bridge: SyncASGIBridge) -> None:
        self._bridge = bridge

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        return self._bridge.handle_request(request)


@pytest.fixture
def client(bridge) -> GraspClient:
    return GraspClient("http://grasp.test", transport=Borrowed(bridge))


def _assert_on_scene_surfaces(result) -> None:
    assert result.frame == "base" and len(result) > 0
    heights = result.positions[:, 2]
    on_table = np.abs(heights) < SURFACE_TOL_M
    on_box = np.abs(heights - BOX_TOP_M) < SURFACE_TOL_M
    assert np.all(on_table | on_box), heights
    # Flat faces seen from above: the cup travels down, the normal points up.
    assert np.all(result.approaches[:, 2] < -0.9) and np.all(result.normals[:, 2] > 0.9)
    np.testing.assert_allclose(np.linalg.norm(result.quaternions, axis=1), 1.0, atol=1e-6)
    assert np.all((result.scores >= 0) & (result.scores <= 1))
    assert np.all(np.diff(result.scores) <= 1e-12)
    assert [g.rank for g in result] == list(range(len(result)))


def test_sync_client_gets_typed_base_frame_grasps_on_the_scene(client):
    with client:
        result = client.predict(DEPTH_MM, INTRINSICS, T_BASE_CAM, top_k=TOP_K,
                                policy="analytic", request_id="client-e2e-1")
    _assert_on_scene_surfaces(result)
    assert len(result) <= TOP_K
    assert result.request_id == "client-e2e-1"
    assert result.timings_ms["total"] > 0 and result.model.name


def test_probes_and_models_through_the_client(client):
    with client:
        assert client.health().status
        assert client.ready() is True
        models = client.models()
    assert models.default_policy in ("learned", "analytic")


def test_non_rigid_extrinsics_raise_validation_error_naming_the_field(client):
    stretched = T_BASE_CAM.copy()
    stretched[:3, :3] *= 2.0
    with client, pytest.raises(ValidationError) as info:
        client.predict(DEPTH_MM, INTRINSICS, stretched)
    error = info.value
    assert error.status_code == 422 and "camera_to_base" in error.message
    assert error.request_id


def test_exclude_regions_are_honoured_by_the_service(client):
    with client:
        first = client.predict(DEPTH_MM, INTRINSICS, T_BASE_CAM, top_k=TOP_K, policy="analytic")
        best = first.positions[0]
        radius = 0.05
        second = client.predict(DEPTH_MM, INTRINSICS, T_BASE_CAM, top_k=TOP_K,
                                policy="analytic", exclude=[(best, radius)])
    assert len(second) > 0
    assert np.all(np.linalg.norm(second.positions - best, axis=1) >= radius - 1e-9)


def test_fallback_walk_against_the_real_app(client):
    with client:
        outcome = pick_with_fallback(client, DEPTH_MM, INTRINSICS, T_BASE_CAM, top_k=2,
                                     policy="analytic", exclude_radius_m=0.03, max_attempts=4,
                                     try_pick=lambda grasp: False)
    assert outcome.reason == "max_attempts" and outcome.requests == 2
    failed = np.array([g.position for g in outcome.failures])
    # The re-asked grasps keep clear of the two failures of the first list.
    second_list = failed[2:]
    for position in failed[:2]:
        assert np.all(np.linalg.norm(second_list - position, axis=1) >= 0.03 - 1e-9)


def test_cli_predict_through_the_real_app(bridge, tmp_path, capsys):
    depth_path, k_path, t_path = tmp_path / "d.png", tmp_path / "K.txt", tmp_path / "T.txt"
    Image.fromarray(DEPTH_MM).save(depth_path)
    np.savetxt(k_path, K)
    np.savetxt(t_path, T_BASE_CAM)
    code = cli.main(["predict", str(depth_path), "--intrinsics", str(k_path), "--extrinsics",
                     str(t_path), "--policy", "analytic", "--top-k", "3", "--overlay",
                     str(tmp_path / "o.png")], transport=Borrowed(bridge))
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "position [m, base]" in out and (tmp_path / "o.png").is_file()


# --------------------------------------------------------------------------- score

CENTRE = [float(WIDTH // 2), float(HEIGHT // 2)]


def test_sync_client_scores_points_and_says_why_one_is_off_the_image(client):
    with client:
        result = client.score(DEPTH_MM, INTRINSICS, T_BASE_CAM,
                              [{"pixel": CENTRE}, {"pixel": [1e4, 1e4]}])
    assert [s.valid for s in result.scores] == [True, False]
    assert result.scores[1].reason == "outside the image" and result.scores[1].seal is None


def test_cli_score_through_the_real_app(bridge, tmp_path, capsys):
    depth_path, k_path, t_path = tmp_path / "d.png", tmp_path / "K.txt", tmp_path / "T.txt"
    Image.fromarray(DEPTH_MM).save(depth_path)
    np.savetxt(k_path, K)
    np.savetxt(t_path, T_BASE_CAM)
    code = cli.main(["score", str(depth_path), "--intrinsics", str(k_path), "--extrinsics",
                     str(t_path), "--pixel", f"{CENTRE[0]},{CENTRE[1]}", "--position",
                     "0,0,5"], transport=Borrowed(bridge))
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "seal" in out and "not scored: behind the camera" in out


def test_async_client_scores_the_box_top():
    async def run():
        app = create_app(Settings())
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app)
            async with AsyncGraspClient("http://grasp.test", transport=transport) as client:
                return await client.score(DEPTH_MM, INTRINSICS, T_BASE_CAM, pixels=[CENTRE])

    (score,) = asyncio.run(run()).scores
    assert score.valid and score.seal is not None and score.seal > 0.5
    assert score.position is not None and abs(score.position[2] - BOX_TOP_M) < SURFACE_TOL_M
    assert score.approach is not None and score.approach[2] < -0.99


def test_async_client_through_asgi_transport(app):
    async def run():
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app)
            async with AsyncGraspClient("http://grasp.test", transport=transport) as client:
                ready = await client.ready()
                result = await client.predict(DEPTH_MM, INTRINSICS, T_BASE_CAM, top_k=TOP_K,
                                              policy="analytic")
                reflecting = np.diag([1.0, 1.0, -1.0, 1.0])  # det -1: a mirror, not a pose
                with pytest.raises(ValidationError, match="camera_to_base"):
                    await client.predict(DEPTH_MM, INTRINSICS, reflecting)
        return ready, result

    ready, result = asyncio.run(run())
    assert ready is True
    _assert_on_scene_surfaces(result)


# --------------------------------------------------------------------------- real sockets


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((LOOPBACK, 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def live_url() -> Iterator[str]:
    """A fresh app served by uvicorn on a loopback port, for the length of the module."""
    uvicorn = pytest.importorskip("uvicorn")
    port = _free_port()
    config = uvicorn.Config(create_app(Settings()), host=LOOPBACK, port=port,
                            log_level="warning", lifespan="on")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    url = f"http://{LOOPBACK}:{port}"
    with GraspClient(url, retry=NO_RETRIES) as probe:
        if not probe.wait_until_ready(SERVER_START_TIMEOUT_S, poll_interval_s=0.05):
            pytest.fail(f"uvicorn did not become ready on {url}")
    yield url
    server.should_exit = True
    thread.join(SERVER_START_TIMEOUT_S)


def test_client_over_real_http_on_loopback(live_url):
    with GraspClient(live_url, timeout=30.0) as client:
        result = client.predict(DEPTH_MM, INTRINSICS, T_BASE_CAM, top_k=3, policy="analytic",
                                request_id="loopback-1")
        with pytest.raises(ValidationError, match="camera_to_base"):
            client.predict(DEPTH_MM, INTRINSICS, np.diag([1.0, 1.0, -1.0, 1.0]))
    _assert_on_scene_surfaces(result)
    assert result.request_id == "loopback-1"


def test_closed_port_raises_connection_error_after_retries():
    url = f"http://{LOOPBACK}:{_free_port()}"  # nothing listens there any more
    sleeps: list[float] = []
    retry = RetryPolicy(max_attempts=3, initial_backoff_s=0.01)
    client = GraspClient(url, retry=retry, sleep=sleeps.append)
    with client, pytest.raises(APIConnectionError, match="cannot reach"):
        client.health()
    assert len(sleeps) == 2

