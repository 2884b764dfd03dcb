"""The OpenAPI document: FastAPI's, plus what FastAPI cannot infer.

The predict route reads its body itself (it accepts JSON and multipart), so FastAPI
does not see the request models; they are added here as component schemas, and the
API-key schemes are declared so that ``/docs`` can send a key. The document does not
depend on settings (auth on or off gives the same schema), which keeps the golden file
in the tests meaningful.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from service import schemas
from service.api.auth import API_KEY_HEADER, DOC_PATHS, PROBE_PATHS

REF_TEMPLATE = "#/components/schemas/{model}"
SECURITY_SCHEMES: dict[str, Any] = {
    "bearerAuth": {
        "type": "http",
        "scheme": "bearer",
        "description": "An API key, when the server runs with auth_enabled.",
    },
    "apiKeyHeader": {
        "type": "apiKey",
        "in": "header",
        "name": API_KEY_HEADER,
        "description": "The same API key in a header of its own.",
    },
}
#: Security of protected operations: either scheme, or none when auth is off.
OPERATION_SECURITY: list[dict[str, list[str]]] = [{"bearerAuth": []}, {"apiKeyHeader": []}, {}]


def _request_components() -> dict[str, Any]:
    components: dict[str, Any] = {}
    for model in (schemas.PredictRequest, schemas.PredictOptions, schemas.ScoreRequest,
                  schemas.ScoreOptions):
        schema = model.model_json_schema(ref_template=REF_TEMPLATE, mode="validation")
        components.update(schema.pop("$defs", {}))
        components[model.__name__] = schema
    return components


def build_openapi(app: FastAPI) -> dict[str, Any]:
    """The app's OpenAPI document (cached on the app after the first call)."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    document = get_openapi(
        title=app.title,
        version=app.version,
        description=app.description,
        routes=app.routes,
    )
    components = document.setdefault("components", {})
    component_schemas = components.setdefault("schemas", {})
    for name, schema in _request_components().items():
        component_schemas.setdefault(name, schema)
    components["securitySchemes"] = SECURITY_SCHEMES
    open_paths = DOC_PATHS | PROBE_PATHS
    for path, operations in document.get("paths", {}).items():
        if path in open_paths:
            continue
        for operation in operations.values():
            operation["security"] = OPERATION_SECURITY
    app.openapi_schema = document
    return document
