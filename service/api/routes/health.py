"""Liveness, readiness and the Prometheus scrape endpoint."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response

from service.api.deps import STARTING_MESSAGE, MetricsDep
from service.api.metrics import METRICS_CONTENT_TYPE
from service.api.registry import CODE_NOT_READY, PolicyRegistry
from service.errors import ServiceUnavailableError
from service.schemas import ErrorResponse, HealthResponse

router = APIRouter(tags=["health"])

STATUS_OK = "ok"
STATUS_READY = "ready"


@router.get("/healthz", response_model=HealthResponse, summary="Liveness")
async def healthz() -> HealthResponse:
    """200 while the process lives and answers HTTP.

    ``async`` on purpose: liveness is answered on the event loop, so it stays fast
    even when every worker thread is busy with inferences."""
    return HealthResponse(status=STATUS_OK)


@router.get(
    "/readyz",
    response_model=HealthResponse,
    summary="Readiness",
    responses={503: {"model": ErrorResponse, "description": "Not ready; the message says why."}},
)
async def readyz(request: Request, metrics: MetricsDep) -> HealthResponse:
    """200 once the default policy can answer (a verified learned model where one is
    configured); 503 ``not_ready`` with the reason (missing or corrupted model) before."""
    registry: PolicyRegistry | None = getattr(request.app.state, "registry", None)
    ready, reason = (False, STARTING_MESSAGE) if registry is None else registry.readiness()
    metrics.ready.set(1 if ready else 0)
    if not ready:
        raise ServiceUnavailableError(reason, code=CODE_NOT_READY,
                                      retry_after_s=request.app.state.settings.retry_after_s)
    return HealthResponse(status=STATUS_READY, detail=reason)


@router.get(
    "/metrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}, "description": "Prometheus text format."}},
)
def metrics_endpoint(metrics: MetricsDep) -> Response:
    """Every metric of this process in the Prometheus text exposition format."""
    return Response(metrics.render(), media_type=METRICS_CONTENT_TYPE)
