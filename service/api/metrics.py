"""Prometheus metrics of one app, in the app's own ``CollectorRegistry``.

A registry per app (not prometheus_client's global one) lets tests build many apps in
one process and keeps ``/metrics`` limited to this service's series.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.exposition import generate_latest

from service.types import ModelIdentity

METRIC_PREFIX = "suction_grasp"
#: Prometheus text exposition content type.
METRICS_CONTENT_TYPE = CONTENT_TYPE_LATEST
#: Request latency buckets, seconds: from a fast health probe to the 10 s deadline.
REQUEST_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
#: Stage latency buckets, seconds (stages are fractions of a request).
STAGE_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0)
#: Route label of requests no route matched (kept apart so scanners cannot blow up
#: the label cardinality with random paths).
UNMATCHED_ROUTE = "unmatched"
_MS_PER_S = 1000.0


class ServiceMetrics:
    """Every metric the service exports; methods are safe to call from any thread."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        self.requests = Counter(
            f"{METRIC_PREFIX}_http_requests",
            "HTTP requests answered, by route template, method and status code.",
            ["route", "method", "status"],
            registry=self.registry,
        )
        self.request_latency = Histogram(
            f"{METRIC_PREFIX}_http_request_duration_seconds",
            "Time from receiving a request to the end of its response, by route template.",
            ["route"],
            buckets=REQUEST_BUCKETS_S,
            registry=self.registry,
        )
        self.stage_latency = Histogram(
            f"{METRIC_PREFIX}_stage_duration_seconds",
            "Time per predict stage (the keys of timings_ms), by stage and policy.",
            ["stage", "policy"],
            buckets=STAGE_BUCKETS_S,
            registry=self.registry,
        )
        self.inflight = Gauge(
            f"{METRIC_PREFIX}_inferences_in_flight",
            "Inferences running now.",
            registry=self.registry,
        )
        self.queued = Gauge(
            f"{METRIC_PREFIX}_inferences_queued",
            "Requests waiting for an inference slot.",
            registry=self.registry,
        )
        self.rejected = Counter(
            f"{METRIC_PREFIX}_rejected_requests",
            "Requests refused before or instead of an inference, by reason.",
            ["reason"],
            registry=self.registry,
        )
        self.model_info = Gauge(
            f"{METRIC_PREFIX}_model_info",
            "Loaded models and policies (value 1), with their identity as labels.",
            ["policy", "name", "version", "sha256"],
            registry=self.registry,
        )
        self.ready = Gauge(
            f"{METRIC_PREFIX}_ready",
            "1 while the default policy can answer, else 0.",
            registry=self.registry,
        )
        self.grasps_returned = Histogram(
            f"{METRIC_PREFIX}_grasps_returned",
            "Grasps per successful predict answer.",
            buckets=(0, 1, 2, 5, 10, 20, 50, 100),
            registry=self.registry,
        )

    def observe_request(self, route: str, method: str, status: int, latency_s: float) -> None:
        """Count one answered request and its latency."""
        self.requests.labels(route=route, method=method, status=str(status)).inc()
        self.request_latency.labels(route=route).observe(latency_s)

    def observe_stages(self, timings_ms: Mapping[str, float], policy: str) -> None:
        """Record the per-stage timings (milliseconds) of one prediction."""
        for stage, milliseconds in timings_ms.items():
            self.stage_latency.labels(stage=stage, policy=policy).observe(
                milliseconds / _MS_PER_S
            )

    def reject(self, reason: str) -> None:
        """Count one request refused for ``reason`` (overloaded, body_too_large, ...)."""
        self.rejected.labels(reason=reason).inc()

    def set_queue(self, running: int, waiting: int) -> None:
        """Publish the limiter's state."""
        self.inflight.set(running)
        self.queued.set(waiting)

    def set_models(self, models: Iterable[tuple[str, ModelIdentity]]) -> None:
        """Publish the identity of every loaded (policy, model)."""
        self.model_info.clear()
        for policy, identity in models:
            self.model_info.labels(
                policy=policy, name=identity.name, version=identity.version,
                sha256=identity.sha256,
            ).set(1)

    def render(self) -> bytes:
        """The Prometheus text exposition of every metric."""
        return generate_latest(self.registry)
