"""docker/docker-compose.yml: builds this image and has Prometheus scrape it."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import yaml

COMPOSE = Path("docker/docker-compose.yml")
SERVICE = "suction-grasp"
ENV_PREFIX = "SUCTION_GRASP_"


@pytest.fixture(scope="module")
def compose(repo_root) -> dict:
    return yaml.safe_load((repo_root / COMPOSE).read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def service(compose) -> dict:
    return compose["services"][SERVICE]


def _served_port(service: dict) -> int:
    command = service["command"]
    return int(command[command.index("--port") + 1])


def test_service_builds_the_repository_dockerfile(repo_root, service):
    compose_dir = (repo_root / COMPOSE).parent
    context = (compose_dir / service["build"]["context"]).resolve()
    assert context == repo_root, "the build context is the repository root"
    assert (context / service["build"]["dockerfile"]).resolve() == repo_root / "docker/Dockerfile"


def test_ports_are_published_on_loopback_only(compose):
    for name, definition in compose["services"].items():
        for mapping in definition.get("ports", []):
            assert str(mapping).startswith("127.0.0.1:"), (name, mapping)


def test_service_container_is_hardened(service):
    assert service["read_only"] is True
    assert "/tmp" in service["tmpfs"]
    assert service["cap_drop"] == ["ALL"]
    assert str(service["cpus"]) == "2"


def test_service_environment_is_valid_settings(service, monkeypatch):
    settings_module = pytest.importorskip("service.settings")
    fields = set(settings_module.Settings.model_fields)
    for name in list(os.environ):
        if name.startswith(ENV_PREFIX):
            monkeypatch.delenv(name)
    for name, value in service["environment"].items():
        assert name.startswith(ENV_PREFIX) and name.removeprefix(ENV_PREFIX).lower() in fields
        monkeypatch.setenv(name, str(value))
    settings_module.Settings()


def test_prometheus_scrapes_the_service_metrics(repo_root, compose, service):
    prometheus = compose["services"]["prometheus"]
    compose_dir = (repo_root / COMPOSE).parent
    (config_mount,) = [v for v in prometheus["volumes"] if v.endswith("prometheus.yml:ro")]
    host_path = compose_dir / config_mount.split(":")[0]
    assert host_path.is_file()
    config = yaml.safe_load(host_path.read_text(encoding="utf-8"))
    (job,) = [j for j in config["scrape_configs"] if j["job_name"] == SERVICE]
    assert job.get("metrics_path", "/metrics") == "/metrics"
    targets = [t for group in job["static_configs"] for t in group["targets"]]
    assert f"{SERVICE}:{_served_port(service)}" in targets
    assert prometheus["depends_on"][SERVICE]["condition"] == "service_healthy"
