"""Through a real uvicorn on 127.0.0.1: requests over TCP, graceful shutdown, the CLI."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest
import uvicorn

from service.api import create_app
from service.settings import Settings

REPO_ROOT = Path(__file__).resolve().parents[3]
START_TIMEOUT_S = 60.0
WAIT_S = 10.0


def _free_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    return sock


@contextmanager
def _uvicorn(app, graceful_s: int = 5) -> Iterator[tuple[str, uvicorn.Server]]:
    sock = _free_socket()
    config = uvicorn.Config(app, log_config=None, access_log=False, lifespan="on",
                            timeout_graceful_shutdown=graceful_s)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + START_TIMEOUT_S
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.01)
    host, port = sock.getsockname()
    try:
        yield f"http://{host}:{port}", server
    finally:
        server.should_exit = True
        thread.join(WAIT_S)
        sock.close()


def test_predict_over_loopback_tcp(h) -> None:
    stack = h.ProbeStack()
    app = create_app(Settings(), analytic_factory=stack.analytic,
                     predictor_factory=stack.predictor)
    with _uvicorn(app) as (url, _), httpx.Client(base_url=url, timeout=WAIT_S) as client:
        assert client.get("/readyz").status_code == 200
        response = client.post("/v1/predict", json=h.json_request(),
                               headers={"X-Request-ID": "tcp-1"})
        assert response.status_code == 200, response.text
        assert response.headers["X-Request-ID"] == "tcp-1"
        assert response.json()["grasps"][0]["pixel"] == [5.0, 3.0]
        h.assert_error(client.post("/v1/predict", json={"depth": 1}), 422, "invalid_field")
        assert client.get("/healthz").status_code == 200


def test_oversized_upload_is_refused_over_tcp(h) -> None:
    stack = h.ProbeStack()
    app = create_app(Settings(max_body_bytes=1024), analytic_factory=stack.analytic,
                     predictor_factory=stack.predictor)
    with _uvicorn(app) as (url, _), httpx.Client(base_url=url, timeout=WAIT_S) as client:
        response = client.post("/v1/predict", content=b"{" + b" " * 100_000 + b"}",
                               headers={"Content-Type": "application/json"})
        h.assert_error(response, 413, "payload_too_large")
        assert client.get("/healthz").status_code == 200


def test_shutdown_lets_the_in_flight_request_finish(h) -> None:
    stack = h.ProbeStack()
    app = create_app(Settings(), analytic_factory=stack.analytic,
                     predictor_factory=stack.predictor)
    gate = threading.Event()
    results: list[int] = []
    with _uvicorn(app) as (url, server):
        stack.each(gate=gate)

        def call() -> None:
            with httpx.Client(base_url=url, timeout=WAIT_S) as client:
                results.append(client.post("/v1/predict", json=h.json_request()).status_code)

        caller = threading.Thread(target=call)
        caller.start()
        assert stack.predictors[0].started.acquire(timeout=WAIT_S)
        server.should_exit = True  # what SIGTERM does
        time.sleep(0.2)
        gate.set()
        caller.join(WAIT_S)
    assert results == [200]


@pytest.mark.slow
def test_serve_command_answers_logs_json_and_stops_on_sigterm(tmp_path) -> None:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    env = {**os.environ, "SUCTION_GRASP_MAX_INFLIGHT": "1"}
    process = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1",
         "--port", str(port), "--log-format", "json", "--no-bundled-model"],
        cwd=REPO_ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            try:
                response = httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1.0,
                                     headers={"X-Request-ID": "cli-probe"})
                break
            except httpx.TransportError:
                if time.monotonic() > deadline or process.poll() is not None:
                    raise AssertionError("serve did not come up") from None
                time.sleep(0.1)
        assert response.status_code == 200
        assert httpx.get(f"http://127.0.0.1:{port}/v1/models").json()["default_policy"] \
            == "analytic"
    finally:
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=WAIT_S * 3)
    # uvicorn re-raises the signal it handled once shutdown is complete.
    assert process.returncode in (0, -signal.SIGTERM), stderr
    lines = [json.loads(line) for line in stderr.splitlines() if line.startswith("{")]
    assert any(entry["message"] == "stopped" for entry in lines), stderr  # lifespan closed
    access = [entry for entry in lines if entry.get("route") == "/v1/models"]
    assert access and access[0]["status"] == 200 and "latency_ms" in access[0]
    assert any("ready" in entry["message"] for entry in lines)


def test_serve_registers_with_the_client_command_line(monkeypatch: pytest.MonkeyPatch) -> None:
    from importlib import metadata

    import clients.cli as client_cli
    from service import cli

    entry_point = metadata.EntryPoint(name="serve", value="service.cli:register",
                                      group=client_cli.COMMAND_GROUP)
    monkeypatch.setattr(client_cli.metadata, "entry_points",
                        lambda group: [entry_point] if group == client_cli.COMMAND_GROUP else [])
    args = client_cli.build_parser().parse_args(
        ["serve", "--host", "0.0.0.0", "--port", "9001", "--model", "models/net"])
    assert args.func is cli.run_serve
    settings = cli.settings_from_args(args)
    assert (settings.host, settings.port, str(settings.model_dir)) == ("0.0.0.0", 9001,
                                                                       "models/net")


def test_serve_with_invalid_settings_exits_2(monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    from service import cli

    monkeypatch.setenv("SUCTION_GRASP_MAX_INFLIGHT", "0")
    assert cli.main(["serve", "--port", "9002"]) == cli.EXIT_BAD_SETTINGS
    assert "max_inflight" in capsys.readouterr().err


def _serve_args(*argv: str):
    import argparse

    from service import cli

    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers())
    return parser.parse_args(["serve", *argv])


@pytest.fixture
def bundled(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    import service.models

    monkeypatch.delenv("SUCTION_GRASP_MODEL_DIR", raising=False)
    monkeypatch.setattr(service.models, "bundled_model_dir", lambda: tmp_path)
    return tmp_path


def test_serve_defaults_to_the_bundled_model(bundled: Path) -> None:
    from service import cli

    assert cli.settings_from_args(_serve_args()).model_dir == bundled


def test_serve_model_option_and_environment_beat_the_bundled_model(
        bundled: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from service import cli

    assert cli.settings_from_args(_serve_args("--model", "mine")).model_dir == Path("mine")
    monkeypatch.setenv("SUCTION_GRASP_MODEL_DIR", "from-env")
    assert cli.settings_from_args(_serve_args()).model_dir == Path("from-env")


def test_serve_can_skip_the_bundled_model(bundled: Path) -> None:
    from service import cli

    assert cli.settings_from_args(_serve_args("--no-bundled-model")).model_dir is None
