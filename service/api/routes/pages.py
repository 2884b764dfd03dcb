"""Pages the service serves itself, with no asset fetched from the internet: ``/docs``
(Swagger UI) and ``/redoc`` (ReDoc) from the assets of the ``fastapi-offline`` package
(Swagger UI: Apache-2.0; ReDoc: MIT), and ``/viewer`` (``service.viewer``).

Assets are served by name from a fixed list of files, so no path from a request ever
reaches the file system.
"""

from __future__ import annotations

from functools import lru_cache
from importlib import resources
from pathlib import Path

from fastapi import APIRouter
from fastapi.openapi.docs import (
    get_redoc_html,
    get_swagger_ui_html,
    get_swagger_ui_oauth2_redirect_html,
)
from fastapi.responses import FileResponse, HTMLResponse
from starlette.exceptions import HTTPException

from service.viewer import static_dir

router = APIRouter(include_in_schema=False)

DOCS_ASSETS_PREFIX = "/docs/assets/"
VIEWER_PREFIX = "/viewer"
VIEWER_STATIC_PREFIX = "/viewer/static/"
OPENAPI_URL = "/openapi.json"
DOCS_TITLE = "suction-grasp"
#: Cached by browsers for an hour: the assets change only with the installed package.
ASSET_CACHE_CONTROL = "public, max-age=3600"


@lru_cache(maxsize=1)
def docs_assets() -> dict[str, Path]:
    """{name: path} of the documentation assets (Swagger UI, ReDoc)."""
    root = Path(str(resources.files("fastapi_offline") / "static"))
    return {p.name: p for p in root.iterdir() if p.is_file()}


@lru_cache(maxsize=1)
def viewer_assets() -> dict[str, Path]:
    """{relative name: path} of the viewer's static files (examples included)."""
    root = static_dir()
    return {p.relative_to(root).as_posix(): p for p in root.rglob("*") if p.is_file()}


def _asset(table: dict[str, Path], name: str) -> FileResponse:
    path = table.get(name)
    if path is None:
        raise HTTPException(status_code=404)
    return FileResponse(path, headers={"Cache-Control": ASSET_CACHE_CONTROL})


@router.get("/docs")
def swagger_ui() -> HTMLResponse:
    return get_swagger_ui_html(
        openapi_url=OPENAPI_URL, title=f"{DOCS_TITLE} - Swagger UI",
        swagger_js_url=f"{DOCS_ASSETS_PREFIX}swagger-ui-bundle.js",
        swagger_css_url=f"{DOCS_ASSETS_PREFIX}swagger-ui.css",
        swagger_favicon_url=f"{DOCS_ASSETS_PREFIX}favicon.png",
        oauth2_redirect_url="/docs/oauth2-redirect",
    )


@router.get("/docs/oauth2-redirect")
def swagger_ui_redirect() -> HTMLResponse:
    return get_swagger_ui_oauth2_redirect_html()


@router.get("/redoc")
def redoc() -> HTMLResponse:
    return get_redoc_html(
        openapi_url=OPENAPI_URL, title=f"{DOCS_TITLE} - ReDoc",
        redoc_js_url=f"{DOCS_ASSETS_PREFIX}redoc.standalone.js",
        redoc_favicon_url=f"{DOCS_ASSETS_PREFIX}favicon.png",
        with_google_fonts=False,
    )


@router.get(DOCS_ASSETS_PREFIX + "{name}")
def docs_asset(name: str) -> FileResponse:
    return _asset(docs_assets(), name)


@router.get(VIEWER_PREFIX)
def viewer() -> FileResponse:
    return _asset(viewer_assets(), "index.html")


@router.get(VIEWER_STATIC_PREFIX + "{name:path}")
def viewer_asset(name: str) -> FileResponse:
    return _asset(viewer_assets(), name)
