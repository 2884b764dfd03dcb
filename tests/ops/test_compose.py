"""docker/docker-compose.yml: builds this image and has Prometheus scrape it."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest
import yaml

COMPOSE = Path("docker/docker-compose.yml")
SERVICE = "suction-grasp"
ENV_PREFIX = "SUCTION_GRASP_"
#: Thread-pool sizes of native libraries, which must match the container's CPUs.
NATIVE_THREAD_VARIABLES = {"OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"}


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
        if name in NATIVE_THREAD_VARIABLES:
            assert str(value) == str(service["cpus"]), name
            continue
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


def _exported_metric_names(asgi_responses) -> set[str]:
    """Series names the app's /metrics can carry (histograms with their suffixes)."""
    app_module = pytest.importorskip("service.api.app", reason="service extra not installed")
    settings = pytest.importorskip("service.settings").Settings()
    (response,) = asgi_responses(app_module.create_app(settings), [("GET", "/metrics", {})])
    names: set[str] = set()
    for line in response.text.splitlines():
        if line.startswith("# TYPE "):
            _, _, name, kind = line.split()
            names.add(name)
            if kind == "histogram":
                names.update(f"{name}{suffix}" for suffix in ("_bucket", "_sum", "_count"))
    return names


def test_alert_rules_are_loaded_and_use_exported_metrics(repo_root, compose, asgi_responses):
    compose_dir = (repo_root / COMPOSE).parent
    config = yaml.safe_load((compose_dir / "prometheus.yml").read_text(encoding="utf-8"))
    (rule_file,) = config["rule_files"]
    mounts = {}  # container path -> host path, of the bind mounts
    for volume in compose["services"]["prometheus"]["volumes"]:
        if volume.startswith("./"):
            host, container = volume.split(":")[:2]
            mounts[container] = host
    assert rule_file in mounts, "prometheus.yml loads a rule file compose does not mount"
    rules = yaml.safe_load((compose_dir / mounts[rule_file]).read_text(encoding="utf-8"))
    exported = _exported_metric_names(asgi_responses)
    alerts = [rule for group in rules["groups"] for rule in group["rules"]]
    assert {"SuctionGraspNotReady", "SuctionGraspShedding"} <= {a["alert"] for a in alerts}
    for alert in alerts:
        expr = alert["expr"]
        assert expr.count("(") == expr.count(")"), alert["alert"]
        for name in re.findall(r"\bsuction_grasp_\w+", expr):
            assert name in exported, f"{alert['alert']}: {name} is not exported by /metrics"
