"""Pages the service serves itself: /docs and /redoc with packaged assets (no CDN), and
the viewer, reachable without an API key."""

from __future__ import annotations

import re

import pytest

from service.api import create_app
from service.settings import Settings


@pytest.fixture
def client(h):
    settings = Settings(auth_enabled=True, api_keys=[h.API_KEY])
    with h.TestClient(create_app(settings)) as c:
        yield c


@pytest.mark.parametrize("path", ["/docs", "/redoc", "/viewer"])
def test_page_loads_every_script_and_style_from_the_service_itself(client, path) -> None:
    response = client.get(path)
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/html")
    urls = re.findall(r'(?:src|href)="([^"]+)"', response.text)
    assert urls
    for url in urls:
        assert not url.startswith(("http:", "https:", "//")), url
        if url.endswith((".js", ".css", ".png")):
            asset = client.get(url if url.startswith("/") else f"/viewer/{url}")
            assert asset.status_code == 200, url
            assert len(asset.content) > 0


def test_unknown_assets_are_404_with_the_error_body(client, h) -> None:
    h.assert_error(client.get("/docs/assets/%2e%2e%2fpyproject.toml"), 404, "not_found")
    h.assert_error(client.get("/docs/assets/nope.js"), 404, "not_found")
    h.assert_error(client.get("/viewer/static/nope.js"), 404, "not_found")


def test_the_api_still_needs_a_key_while_pages_do_not(client, h) -> None:
    h.assert_error(client.post("/v1/score", json={}), 401, "unauthorized")
    assert client.get("/viewer/static/viewer.js").status_code == 200
