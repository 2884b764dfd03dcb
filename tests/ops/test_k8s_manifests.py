"""Kubernetes manifests in docker/k8s: schema-valid and consistent with the service.

Schema validation is offline (kubernetes-validate bundles the API schemas); the
rest checks what a schema cannot: probes hit real routes, every ConfigMap entry is a
real setting that validates, the Secret feeds the setting that names it, labels and
ports line up, and termination leaves uvicorn time to drain.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

K8S_DIR = Path("docker/k8s")
#: Oldest and newest Kubernetes minor versions the manifests are validated against.
KUBERNETES_VERSIONS = ("1.30.0", "1.37.0")
#: CPUs one pod is sized for (requests = limits).
POD_CPUS = "2"
KUSTOMIZE_TIMEOUT_S = 60
ENV_PREFIX = "SUCTION_GRASP_"


@pytest.fixture(scope="module")
def manifests(repo_root) -> dict[str, dict]:
    """kind -> the one resource of that kind, from every YAML file except kustomization."""
    resources: dict[str, dict] = {}
    for path in sorted((repo_root / K8S_DIR).glob("*.yaml")):
        if path.name == "kustomization.yaml":
            continue
        for document in yaml.safe_load_all(path.read_text(encoding="utf-8")):
            assert document, f"{path.name}: empty document"
            assert document["kind"] not in resources, f"two {document['kind']} resources"
            resources[document["kind"]] = document
    return resources


@pytest.fixture(scope="module")
def deployment(manifests) -> dict:
    return manifests["Deployment"]


@pytest.fixture(scope="module")
def container(deployment) -> dict:
    (container,) = deployment["spec"]["template"]["spec"]["containers"]
    return container


@pytest.fixture(scope="module")
def config(manifests) -> dict[str, str]:
    return manifests["ConfigMap"]["data"]


def _settings_class():
    settings = pytest.importorskip("service.settings", reason="service extra not installed")
    return settings.Settings


def test_every_resource_the_service_needs_is_there(manifests):
    expected = {"Deployment", "Service", "HorizontalPodAutoscaler", "ConfigMap", "Secret"}
    assert expected <= set(manifests)


@pytest.mark.parametrize("version", KUBERNETES_VERSIONS)
def test_manifests_are_valid_against_the_kubernetes_schema(manifests, version):
    kubernetes_validate = pytest.importorskip("kubernetes_validate")
    for kind, resource in manifests.items():
        try:
            kubernetes_validate.validate(resource, version, strict=True)
        except kubernetes_validate.ValidationError as exc:
            pytest.fail(f"{kind} is invalid for Kubernetes {version}: {exc}")


@pytest.mark.parametrize(
    "breakage",
    ["misspelt field", "wrong type"],
)
def test_schema_validation_rejects_a_broken_deployment(deployment, breakage):
    # Guards the test above against a validator that accepts anything.
    kubernetes_validate = pytest.importorskip("kubernetes_validate")
    broken = yaml.safe_load(yaml.safe_dump(deployment))
    container = broken["spec"]["template"]["spec"]["containers"][0]
    if breakage == "misspelt field":
        container["livenesProbe"] = container.pop("livenessProbe")
    else:
        broken["spec"]["revisionHistoryLimit"] = "five"
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(broken, KUBERNETES_VERSIONS[-1], strict=True)


def test_kustomization_lists_every_manifest(repo_root):
    kustomization = yaml.safe_load((repo_root / K8S_DIR / "kustomization.yaml").read_text())
    files = {p.name for p in (repo_root / K8S_DIR).glob("*.yaml")} - {"kustomization.yaml"}
    assert set(kustomization["resources"]) == files


def test_kustomization_builds_when_kubectl_is_available(repo_root):
    kubectl = shutil.which("kubectl")
    if kubectl is None:
        pytest.skip("kubectl not installed; the schema tests above still ran")
    result = subprocess.run(
        [kubectl, "kustomize", str(K8S_DIR)], cwd=repo_root, capture_output=True, text=True,
        timeout=KUSTOMIZE_TIMEOUT_S,
    )
    assert result.returncode == 0, result.stderr
    kinds = [d["kind"] for d in yaml.safe_load_all(result.stdout)]
    assert "Deployment" in kinds and "HorizontalPodAutoscaler" in kinds


# -------------------------------------------------------------- labels and ports


def test_selectors_match_the_pod_labels(manifests, deployment):
    pod_labels = deployment["spec"]["template"]["metadata"]["labels"]
    selectors = {
        "Deployment": deployment["spec"]["selector"]["matchLabels"],
        "Service": manifests["Service"]["spec"]["selector"],
    }
    if "PodDisruptionBudget" in manifests:
        selectors["PodDisruptionBudget"] = manifests["PodDisruptionBudget"]["spec"]["selector"][
            "matchLabels"
        ]
    for kind, selector in selectors.items():
        assert selector and selector.items() <= pod_labels.items(), kind


def test_service_and_probes_target_the_served_port(manifests, deployment, container):
    args = container["args"]
    served = int(args[args.index("--port") + 1])
    assert args[args.index("--host") + 1] == "0.0.0.0"
    ports = {p["name"]: p["containerPort"] for p in container["ports"]}
    assert served in ports.values()
    target = manifests["Service"]["spec"]["ports"][0]["targetPort"]
    assert ports.get(target, target) == served
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        port = container[probe]["httpGet"]["port"]
        assert ports.get(port, port) == served, probe
    annotations = deployment["spec"]["template"]["metadata"]["annotations"]
    assert int(annotations["prometheus.io/port"]) == served


def test_hpa_scales_the_deployment_on_cpu(manifests, deployment):
    spec = manifests["HorizontalPodAutoscaler"]["spec"]
    assert spec["scaleTargetRef"]["kind"] == "Deployment"
    assert spec["scaleTargetRef"]["name"] == deployment["metadata"]["name"]
    assert 1 <= spec["minReplicas"] <= spec["maxReplicas"]
    (metric,) = spec["metrics"]
    assert metric["resource"]["name"] == "cpu"
    assert 0 < metric["resource"]["target"]["averageUtilization"] <= 100


def test_deployment_leaves_the_replica_count_to_the_hpa(deployment):
    # A count here would be re-applied over the autoscaler's on every `kubectl apply`.
    assert "replicas" not in deployment["spec"]


def test_image_name_is_the_one_kustomize_rewrites(repo_root, container):
    kustomization = yaml.safe_load((repo_root / K8S_DIR / "kustomization.yaml").read_text())
    names = {image["name"] for image in kustomization["images"]}
    assert container["image"].split(":")[0] in names


# ------------------------------------------------------------------ probes


def test_probes_point_at_the_health_and_readiness_routes(container):
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    assert container["startupProbe"]["httpGet"]["path"] == "/healthz"


def test_probed_paths_answer_200_from_the_app(container, deployment, asgi_statuses):
    # Through the real app (lifespan included), so a renamed route fails here.
    app_module = pytest.importorskip("service.api.app", reason="service extra not installed")
    paths = {container[p]["httpGet"]["path"] for p in ("startupProbe", "readinessProbe",
                                                       "livenessProbe")}
    paths.add(deployment["spec"]["template"]["metadata"]["annotations"]["prometheus.io/path"])
    statuses = asgi_statuses(app_module.create_app(_settings_class()()), sorted(paths))
    assert statuses == dict.fromkeys(sorted(paths), 200)


# --------------------------------------------------------- resources and security


def test_pod_gets_two_guaranteed_cpus_and_bounded_memory(container):
    resources = container["resources"]
    assert str(resources["requests"]["cpu"]) == POD_CPUS
    assert str(resources["limits"]["cpu"]) == POD_CPUS
    assert resources["requests"]["memory"] == resources["limits"]["memory"]


def test_container_is_non_root_with_a_read_only_root_filesystem(repo_root, deployment, container,
                                                                dockerfile_tools):
    pod = deployment["spec"]["template"]["spec"]["securityContext"]
    security = container["securityContext"]
    assert pod["runAsNonRoot"] is True and security["runAsNonRoot"] is True
    assert security["readOnlyRootFilesystem"] is True
    assert security["allowPrivilegeEscalation"] is False
    assert security["capabilities"]["drop"] == ["ALL"]
    assert pod["seccompProfile"]["type"] == "RuntimeDefault"
    # The same uid the image's USER names, so files the image owns stay readable.
    stages = dockerfile_tools.load(repo_root / "docker" / "Dockerfile")
    image_uid = int(stages[-1].of("USER")[-1].arguments.split(":")[0])
    assert pod["runAsUser"] == image_uid


def test_native_thread_pools_are_capped_at_the_cpu_limit(container):
    env = {item["name"]: item for item in container["env"]}
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        assert env[name]["valueFrom"]["resourceFieldRef"]["resource"] == "limits.cpu", name


def test_tmp_is_a_writable_volume(deployment, container):
    volumes = {v["name"]: v for v in deployment["spec"]["template"]["spec"]["volumes"]}
    mounts = {m["mountPath"]: m for m in container["volumeMounts"]}
    assert "/tmp" in mounts
    assert "emptyDir" in volumes[mounts["/tmp"]["name"]]


def test_termination_grace_covers_prestop_and_uvicorn_drain(deployment, container, config):
    settings = _settings_class()
    grace_s = deployment["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
    prestop = container["lifecycle"]["preStop"]["exec"]["command"]
    assert prestop[0] == "sleep"
    drain_s = float(config.get(f"{ENV_PREFIX}GRACEFUL_SHUTDOWN_S",
                               settings.model_fields["graceful_shutdown_s"].default))
    assert grace_s > float(prestop[1]) + drain_s


def test_rollouts_never_drop_below_the_replica_count(deployment):
    assert deployment["spec"]["strategy"]["rollingUpdate"]["maxUnavailable"] == 0


# --------------------------------------------------------------- settings and keys


def test_configmap_names_only_real_settings(config):
    settings = _settings_class()
    fields = set(settings.model_fields)
    for name in config:
        assert name.startswith(ENV_PREFIX), name
        assert name.removeprefix(ENV_PREFIX).lower() in fields, f"{name} is not a setting"


def _secret_file(manifests, deployment, container) -> tuple[str, str]:
    """(path inside the container, content) of the mounted API-key file."""
    secret = manifests["Secret"]
    volumes = deployment["spec"]["template"]["spec"]["volumes"]
    (volume,) = [v for v in volumes if v.get("secret", {}).get("secretName") ==
                 secret["metadata"]["name"]]
    (mount,) = [m for m in container["volumeMounts"] if m["name"] == volume["name"]]
    assert mount["readOnly"] is True
    (item,) = volume["secret"]["items"]  # the key file only, not the database URL
    return f"{mount['mountPath']}/{item['path']}", secret["stringData"][item["key"]]


def test_configmap_settings_validate_with_the_secret_keys(
    manifests, deployment, container, config, monkeypatch, tmp_path
):
    settings_class = _settings_class()
    key_path, content = _secret_file(manifests, deployment, container)
    assert config[f"{ENV_PREFIX}API_KEYS_FILE"] == key_path
    local_keys = tmp_path / "api-keys"
    local_keys.write_text(content, encoding="utf-8")
    for name in list(os.environ):
        if name.startswith(ENV_PREFIX):
            monkeypatch.delenv(name)
    for name, value in config.items():
        monkeypatch.setenv(name, value)
    monkeypatch.setenv(f"{ENV_PREFIX}API_KEYS_FILE", str(local_keys))
    settings = settings_class()
    assert settings.auth_enabled is True
    assert settings.auth_health is False, "probes and Prometheus must reach the pod without a key"
    assert len(settings.resolved_api_keys()) == 1
    assert settings.max_inflight <= int(POD_CPUS), "more inferences than CPUs only adds latency"


def test_secret_value_is_a_documented_placeholder(repo_root, manifests, deployment, container):
    _, content = _secret_file(manifests, deployment, container)
    text = (repo_root / K8S_DIR / "secret.yaml").read_text(encoding="utf-8")
    assert "PLACEHOLDER" in text and "REPLACE-ME" in content
    assert "REPLACE-ME" in manifests["Secret"]["stringData"]["database-url"]


def test_database_url_comes_from_the_secret_and_validates(manifests, container, config,
                                                         monkeypatch):
    settings_class = _settings_class()
    env = {item["name"]: item for item in container["env"]}
    reference = env[f"{ENV_PREFIX}DATABASE_URL"]["valueFrom"]["secretKeyRef"]
    secret = manifests["Secret"]
    assert reference["name"] == secret["metadata"]["name"]
    url = secret["stringData"][reference["key"]]
    assert f"{ENV_PREFIX}DATABASE_URL" not in config, "a password does not belong in a ConfigMap"
    for name in list(os.environ):
        if name.startswith(ENV_PREFIX):
            monkeypatch.delenv(name)
    monkeypatch.setenv(f"{ENV_PREFIX}DATABASE_URL", url)
    settings = settings_class(_env_file=None)
    assert settings.resolved_database_url().startswith("postgresql+psycopg://")


def test_recorded_frames_go_to_a_shared_persistent_volume(manifests, deployment, container,
                                                        config):
    claim = manifests["PersistentVolumeClaim"]
    assert "ReadWriteMany" in claim["spec"]["accessModes"], "every replica mounts it"
    volumes = {v["name"]: v for v in deployment["spec"]["template"]["spec"]["volumes"]}
    mounts = {m["mountPath"]: m for m in container["volumeMounts"]}
    data_dir = config[f"{ENV_PREFIX}DATA_DIR"]
    volume = volumes[mounts[data_dir]["name"]]
    assert volume["persistentVolumeClaim"]["claimName"] == claim["metadata"]["name"]
    assert not mounts[data_dir].get("readOnly", False)
