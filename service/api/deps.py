"""FastAPI dependencies handing the lifespan's objects to routes.

Routes declare ``registry: RegistryDep`` and so on; nothing is read from module globals,
so every app built by ``create_app`` has its own settings, registry, limiter and metrics.
They are ``async``: each is an attribute lookup, and FastAPI runs a plain ``def``
dependency on its thread pool, a round trip from the event loop per dependency and
request.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.api.limiter import InferenceLimiter
from service.api.metrics import ServiceMetrics
from service.api.registry import CODE_NOT_READY, PolicyRegistry
from service.errors import ServiceUnavailableError
from service.feedback.service import FeedbackService
from service.settings import Settings

STARTING_MESSAGE = "the service is starting; models are not loaded yet"


async def get_settings(request: Request) -> Settings:
    """The app's settings."""
    settings: Settings = request.app.state.settings
    return settings


async def get_metrics(request: Request) -> ServiceMetrics:
    """The app's metrics."""
    metrics: ServiceMetrics = request.app.state.metrics
    return metrics


async def get_registry(request: Request) -> PolicyRegistry:
    """The loaded policies; 503 until the lifespan has loaded them."""
    registry: PolicyRegistry | None = getattr(request.app.state, "registry", None)
    if registry is None:
        raise ServiceUnavailableError(STARTING_MESSAGE, code=CODE_NOT_READY)
    return registry


async def get_limiter(request: Request) -> InferenceLimiter:
    """The inference limiter; 503 until the lifespan has created it."""
    limiter: InferenceLimiter | None = getattr(request.app.state, "limiter", None)
    if limiter is None:
        raise ServiceUnavailableError(STARTING_MESSAGE, code=CODE_NOT_READY)
    return limiter


async def get_feedback(request: Request) -> FeedbackService:
    """The feedback service; 503 until the lifespan has opened it."""
    feedback: FeedbackService | None = getattr(request.app.state, "feedback", None)
    if feedback is None:
        raise ServiceUnavailableError(STARTING_MESSAGE, code=CODE_NOT_READY)
    return feedback


SettingsDep = Annotated[Settings, Depends(get_settings)]
MetricsDep = Annotated[ServiceMetrics, Depends(get_metrics)]
RegistryDep = Annotated[PolicyRegistry, Depends(get_registry)]
LimiterDep = Annotated[InferenceLimiter, Depends(get_limiter)]
FeedbackDep = Annotated[FeedbackService, Depends(get_feedback)]
