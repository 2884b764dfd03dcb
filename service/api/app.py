"""The app factory and its lifespan.

``create_app(settings)`` builds an independent app: its own metrics registry, and, in
the lifespan, its policy registry (models loaded once) and inference limiter, all on
``app.state`` and handed to routes through dependencies (``service.api.deps``).

Middleware, outermost first: request context (request id, access log, metrics, last-
resort 500) → API-key check (when enabled; before any body is read) → body limit →
FastAPI (routing, validation, the error handlers of ``service.api.errors``).

The lifespan also opens the feedback database (``service.feedback``): every predict
answer is queued for its background writer, and the feedback routes read and write it.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from importlib import metadata
from typing import Any

from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

from service.api.auth import ApiKeyMiddleware
from service.api.body_limit import BodyLimitMiddleware
from service.api.context import RequestContextMiddleware
from service.api.errors import install_error_handlers
from service.api.limiter import InferenceLimiter
from service.api.metrics import ServiceMetrics
from service.api.openapi import build_openapi
from service.api.registry import (
    ModelLoader,
    PolicyRegistry,
    PredictorFactory,
    default_analytic_policy,
    default_predictor_factory,
    load_learned_model,
)
from service.api.routes import feedback, health, models, pages, predict, score
from service.codecs.depth import warm_up as warm_up_decoders
from service.feedback.service import FeedbackService
from service.settings import Settings

logger = logging.getLogger(__name__)

API_TITLE = "suction-grasp"
API_DESCRIPTION = (
    "Ranked robot-frame suction grasps from one depth image, its intrinsics and the "
    "camera-to-base transform. Every non-2xx answer has the body "
    '`{"error": {"code", "message", "request_id"}}`. Deadlines give 504 '
    "`deadline_exceeded`; saturation gives 503 `overloaded` with `Retry-After`."
)
DISTRIBUTION = "suction-grasp"


def _version() -> str:
    try:
        return metadata.version(DISTRIBUTION)
    except metadata.PackageNotFoundError:
        return "0.0.0"


def create_app(
    settings: Settings | None = None,
    *,
    model_loader: ModelLoader = load_learned_model,
    analytic_factory: Callable[[], Any] = default_analytic_policy,
    predictor_factory: PredictorFactory = default_predictor_factory,
) -> FastAPI:
    """Build the service.

    Args:
        settings: validated settings (default: from the ``SUCTION_GRASP_*`` environment).
        model_loader: ``loader(directory) -> LoadedModel`` for each model under
            ``settings.model_dir`` (default: verified ONNX bundles, learned policy).
        analytic_factory: builds the analytic policy.
        predictor_factory: ``factory(policies, default_policy)`` -> predictor.
    """
    settings = settings if settings is not None else Settings()
    metrics = ServiceMetrics()
    api_keys = settings.resolved_api_keys() if settings.auth_enabled else ()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        registry = await run_in_threadpool(
            PolicyRegistry.load, settings, model_loader=model_loader,
            analytic_factory=analytic_factory, predictor_factory=predictor_factory,
        )
        # The predictor warms its own compiled loops (``Predictor.warm_up``); the route's
        # PNG reader is warmed here.
        await run_in_threadpool(warm_up_decoders)
        limiter = InferenceLimiter(
            settings.max_inflight, settings.max_queue,
            retry_after_s=settings.retry_after_s,
            on_change=metrics.set_queue, on_reject=metrics.reject,
        )
        ready, reason = registry.readiness()
        metrics.set_models(registry.identities())
        metrics.ready.set(1 if ready else 0)
        metrics.set_success_window(settings.feedback_window)
        # A database that is down does not stop the service: predict answers, answers
        # wait in the recorder's queue and feedback is 503 until the database is back.
        feedback_service = await run_in_threadpool(FeedbackService.open, settings, metrics)
        app.state.registry = registry
        app.state.limiter = limiter
        app.state.feedback = feedback_service
        if ready:
            logger.info("ready: %s (default policy %s)", reason, registry.default_policy)
        else:
            logger.error("not ready: %s", reason)
        try:
            yield
        finally:
            app.state.limiter = None
            await run_in_threadpool(limiter.shutdown)
            app.state.feedback = None
            await run_in_threadpool(feedback_service.close)
            logger.info("stopped")

    app = FastAPI(
        title=API_TITLE,
        description=API_DESCRIPTION,
        version=_version(),
        lifespan=lifespan,
        # Served by ``routes.pages`` from packaged assets: no CDN, so /docs works offline.
        docs_url=None,
        redoc_url=None,
        openapi_url="/openapi.json",
    )
    app.state.settings = settings
    app.state.metrics = metrics
    app.state.registry = None
    app.state.limiter = None
    app.state.feedback = None
    install_error_handlers(app)
    app.include_router(health.router)
    app.include_router(models.router)
    app.include_router(predict.router)
    app.include_router(score.router)
    app.include_router(pages.router)
    app.include_router(feedback.router)
    app.openapi = lambda: build_openapi(app)  # type: ignore[method-assign]

    # add_middleware wraps: the last one added is the outermost.
    app.add_middleware(BodyLimitMiddleware, max_body_bytes=settings.max_body_bytes,
                       read_timeout_s=settings.request_timeout_s, metrics=metrics)
    if settings.auth_enabled:
        app.add_middleware(ApiKeyMiddleware, api_keys=api_keys,
                           protect_probes=settings.auth_health, metrics=metrics)
    app.add_middleware(RequestContextMiddleware, metrics=metrics)
    return app
