"""``GET /v1/models``: what the service can answer with."""

from __future__ import annotations

from fastapi import APIRouter

from service.api.deps import RegistryDep
from service.schemas import ErrorResponse, ModelsResponse

router = APIRouter(tags=["models"])


@router.get(
    "/v1/models",
    response_model=ModelsResponse,
    summary="Loaded models",
    responses={401: {"model": ErrorResponse}, 503: {"model": ErrorResponse}},
)
def list_models(registry: RegistryDep) -> ModelsResponse:
    """The loaded policies and models: name, version, sha256, input point count and the
    metrics of each model's card; ``default`` marks the one that answers by default."""
    return ModelsResponse(models=registry.cards(), default_policy=registry.default_policy)
