"""Settings: documented defaults, the SUCTION_GRASP_ environment, start-up validation."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from service import settings as settings_module
from service.settings import Settings


@pytest.fixture(autouse=True)
def _clean_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    for name in list(os.environ):
        if name.startswith(settings_module.ENV_PREFIX):
            monkeypatch.delenv(name)


def test_defaults_are_the_documented_limits() -> None:
    settings = Settings()
    assert settings.max_body_bytes == 32 * 1024 * 1024
    assert settings.max_image_pixels == 4096 * 4096
    assert (settings.max_inflight, settings.max_queue) == (2, 4)
    assert settings.request_timeout_s == 10.0
    assert settings.auth_enabled is False and settings.auth_health is False
    assert settings.model_dir is None and settings.default_policy is None
    assert (settings.host, settings.port, settings.log_format) == ("127.0.0.1", 8000, "json")


def test_environment_prefix_sets_fields(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SUCTION_GRASP_MAX_INFLIGHT", "3")
    monkeypatch.setenv("SUCTION_GRASP_REQUEST_TIMEOUT_S", "2.5")
    monkeypatch.setenv("SUCTION_GRASP_MODEL_DIR", "models")
    monkeypatch.setenv("SUCTION_GRASP_MODELS", "net-a, net-b")
    monkeypatch.setenv("SUCTION_GRASP_LOG_LEVEL", "debug")
    settings = Settings()
    assert settings.max_inflight == 3 and settings.request_timeout_s == 2.5
    assert settings.model_dir == Path("models") and settings.models == ["net-a", "net-b"]
    assert settings.log_level == "DEBUG"


def test_list_settings_accept_json_too(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SUCTION_GRASP_MODELS", '["net-a"]')
    assert Settings().models == ["net-a"]


def test_explicit_arguments_beat_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SUCTION_GRASP_PORT", "9000")
    assert Settings(port=9100).port == 9100


@pytest.mark.parametrize("changes", [
    {"max_inflight": 0}, {"max_queue": -1}, {"request_timeout_s": 0}, {"port": 70000},
    {"max_body_bytes": 0}, {"log_format": "xml"}, {"unknown_setting": 1},
    {"default_policy": "learned"},
])
def test_invalid_settings_fail_at_construction(changes: dict) -> None:
    with pytest.raises(ValidationError):
        Settings(**changes)


def test_api_keys_are_secret_in_repr() -> None:
    key = "s" * 20
    settings = Settings(auth_enabled=True, api_keys=[key])
    assert key not in repr(settings)
    assert settings.resolved_api_keys() == (key,)


def test_key_file_and_env_keys_are_combined(tmp_path: Path) -> None:
    (tmp_path / "keys").write_text("# comment\n" + "f" * 20 + "\n")
    settings = Settings(auth_enabled=True, api_keys=["e" * 20], api_keys_file=tmp_path / "keys")
    assert settings.resolved_api_keys() == ("e" * 20, "f" * 20)


def test_settings_are_frozen() -> None:
    with pytest.raises(ValidationError):
        Settings().port = 1  # type: ignore[misc]
