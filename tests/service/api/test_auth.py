"""The authentication matrix: off, bearer, X-API-Key, wrong, missing, probe switch."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from service.api.auth import UNAUTHORIZED_MESSAGE, key_matches
from service.settings import Settings

KEY_A = "key-a-" + "a" * 20
KEY_B = "key-b-" + "b" * 20
PROBES = ["/healthz", "/readyz", "/metrics"]


def _auth_settings(**extra) -> Settings:
    return Settings(auth_enabled=True, api_keys=[KEY_A, KEY_B], **extra)


def test_auth_is_off_by_default(client, h) -> None:
    assert client.post("/v1/predict", json=h.json_request()).status_code == 200
    assert client.get("/v1/models").status_code == 200


@pytest.mark.parametrize("key", [KEY_A, KEY_B])
def test_bearer_key_is_accepted(h, key: str) -> None:
    with h.probe_client(_auth_settings()) as (client, _):
        response = client.post("/v1/predict", json=h.json_request(),
                               headers={"Authorization": f"Bearer {key}"})
        assert response.status_code == 200, response.text


def test_bearer_scheme_is_case_insensitive(h) -> None:
    with h.probe_client(_auth_settings()) as (client, _):
        response = client.get("/v1/models", headers={"Authorization": f"bearer {KEY_A}"})
        assert response.status_code == 200


def test_x_api_key_is_accepted(h) -> None:
    with h.probe_client(_auth_settings()) as (client, _):
        response = client.post("/v1/predict", json=h.json_request(), headers={"X-API-Key": KEY_B})
        assert response.status_code == 200, response.text


@pytest.mark.parametrize("headers", [
    {},
    {"Authorization": "Bearer " + "w" * 26},
    {"X-API-Key": KEY_A[:-1]},
    {"Authorization": f"Basic {KEY_A}"},
    {"Authorization": "Bearer "},
    {"X-API-Key": KEY_A + "x"},
], ids=["missing", "wrong-bearer", "prefix", "wrong-scheme", "empty", "longer"])
def test_refusals_are_401_and_all_alike(h, headers: dict[str, str]) -> None:
    with h.probe_client(_auth_settings()) as (client, _):
        response = client.post("/v1/predict", json=h.json_request(), headers=headers)
        error = h.assert_error(response, 401, "unauthorized")
        assert error["message"] == UNAUTHORIZED_MESSAGE
        assert response.headers["WWW-Authenticate"].startswith("Bearer")


def test_unknown_paths_need_a_key_too(h) -> None:
    with h.probe_client(_auth_settings()) as (client, _):
        h.assert_error(client.get("/admin"), 401, "unauthorized")


def test_refusal_does_not_read_the_body(h) -> None:
    with h.probe_client(_auth_settings(max_body_bytes=10)) as (client, _):
        # Over the body limit, but the missing key is answered first.
        h.assert_error(client.post("/v1/predict", json=h.json_request()), 401)


@pytest.mark.parametrize("path", PROBES)
def test_probes_stay_open_by_default(h, path: str) -> None:
    with h.probe_client(_auth_settings()) as (client, _):
        assert client.get(path).status_code == 200


@pytest.mark.parametrize("path", PROBES)
def test_probes_need_a_key_with_their_switch(h, path: str) -> None:
    with h.probe_client(_auth_settings(auth_health=True)) as (client, _):
        h.assert_error(client.get(path), 401, "unauthorized")
        assert client.get(path, headers={"X-API-Key": KEY_A}).status_code == 200


@pytest.mark.parametrize("path", ["/docs", "/openapi.json"])
def test_docs_stay_open(h, path: str) -> None:
    with h.probe_client(_auth_settings(auth_health=True)) as (client, _):
        assert client.get(path).status_code == 200


def test_refusals_are_counted(h) -> None:
    with h.probe_client(_auth_settings()) as (client, _):
        client.get("/v1/models")
        metrics = client.get("/metrics").text
    assert 'suction_grasp_rejected_requests_total{reason="unauthorized"} 1.0' in metrics


def test_keys_load_from_a_file(h, tmp_path) -> None:
    key_file = tmp_path / "keys"
    key_file.write_text(f"# site keys\n{KEY_B}  # robot cell 2\n\n")
    with h.probe_client(Settings(auth_enabled=True, api_keys_file=key_file)) as (client, _):
        assert client.get("/v1/models", headers={"X-API-Key": KEY_B}).status_code == 200
        assert client.get("/v1/models", headers={"X-API-Key": KEY_A}).status_code == 401


def test_keys_load_from_the_environment(h, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SUCTION_GRASP_AUTH_ENABLED", "true")
    monkeypatch.setenv("SUCTION_GRASP_API_KEYS", f"{KEY_A}, {KEY_B}")
    with h.probe_client(Settings()) as (client, _):
        assert client.get("/v1/models", headers={"Authorization": f"Bearer {KEY_B}"}).status_code \
            == 200


def test_auth_without_keys_fails_at_start_up() -> None:
    with pytest.raises(ValidationError, match="at least one key"):
        Settings(auth_enabled=True)


def test_short_keys_fail_at_start_up() -> None:
    with pytest.raises(ValidationError, match="at least 16 characters"):
        Settings(auth_enabled=True, api_keys=["short"])


def test_unreadable_key_file_fails_at_start_up(tmp_path) -> None:
    with pytest.raises(ValidationError, match="cannot be read"):
        Settings(auth_enabled=True, api_keys_file=tmp_path / "missing")


def test_key_matches_checks_every_key() -> None:
    keys = [KEY_A.encode(), KEY_B.encode()]
    assert key_matches(KEY_B.encode(), keys)
    assert not key_matches(b"nope", keys)
    assert not key_matches(b"", keys)
