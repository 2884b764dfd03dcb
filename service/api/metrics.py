"""Prometheus metrics of one app, in the app's own ``CollectorRegistry``.

A registry per app (not prometheus_client's global one) lets tests build many apps in
one process and keeps ``/metrics`` limited to this service's series.
"""

from __future__ import annotations

import threading
from collections import deque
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
#: Outcomes behind the sliding success-rate gauge unless the settings say otherwise.
DEFAULT_SUCCESS_WINDOW = 100


class SuccessWindow:
    """The last ``size`` outcomes per key and their success share; thread-safe."""

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError("size must be at least 1")
        self.size = size
        self._lock = threading.Lock()
        self._outcomes: dict[tuple[str, ...], deque[bool]] = {}

    def add(self, key: tuple[str, ...], success: bool) -> float:
        """Add one outcome under ``key``; the share of successes in its window now."""
        with self._lock:
            window = self._outcomes.setdefault(key, deque(maxlen=self.size))
            window.append(success)
            return sum(window) / len(window)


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

        # -- pick-outcome feedback
        self.feedback_outcomes = Counter(
            f"{METRIC_PREFIX}_feedback_outcomes",
            "Reported pick outcomes, by model name and version, policy, rank and outcome.",
            ["name", "version", "policy", "rank", "outcome"],
            registry=self.registry,
        )
        self.feedback_success_rate = Gauge(
            f"{METRIC_PREFIX}_feedback_success_rate",
            "Share of successes among the last `window` outcomes reported to this process "
            "(seeded from the database at start-up), by model name and version and policy.",
            ["name", "version", "policy", "window"],
            registry=self.registry,
        )
        self.answers_recorded = Counter(
            f"{METRIC_PREFIX}_answers_recorded",
            "Predict answers written to the feedback database.",
            registry=self.registry,
        )
        self.answers_dropped = Counter(
            f"{METRIC_PREFIX}_answers_dropped",
            "Predict answers not recorded, by reason (queue_full, duplicate_request_id, ...).",
            ["reason"],
            registry=self.registry,
        )
        self.record_queue = Gauge(
            f"{METRIC_PREFIX}_record_queue",
            "Predict answers waiting for the background writer.",
            registry=self.registry,
        )
        self.frames_recorded = Counter(
            f"{METRIC_PREFIX}_frames_recorded",
            "Depth frames written to the data directory.",
            registry=self.registry,
        )
        self.frames_bytes = Gauge(
            f"{METRIC_PREFIX}_frames_bytes",
            "Bytes of recorded frames on disk (capped by frames_max_bytes).",
            registry=self.registry,
        )
        self._window = SuccessWindow(DEFAULT_SUCCESS_WINDOW)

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

    def set_success_window(self, size: int) -> None:
        """Use the last ``size`` outcomes for the success-rate gauge (clears it)."""
        self._window = SuccessWindow(size)
        self.feedback_success_rate.clear()

    def observe_outcome(self, name: str, version: str, policy: str, rank: int,
                        success: bool, *, count: bool = True) -> None:
        """Count one reported outcome and move the sliding success rate.

        ``count=False`` only feeds the window (seeding it from earlier outcomes).
        """
        if count:
            self.feedback_outcomes.labels(
                name=name, version=version, policy=policy, rank=str(rank),
                outcome="success" if success else "failure",
            ).inc()
        rate = self._window.add((name, version, policy), success)
        self.feedback_success_rate.labels(
            name=name, version=version, policy=policy, window=str(self._window.size)
        ).set(rate)

    # The recorder's callbacks (service.feedback.recorder.RecorderMetrics).
    def answers_written(self, count: int) -> None:
        self.answers_recorded.inc(count)

    def answer_dropped(self, reason: str) -> None:
        self.answers_dropped.labels(reason=reason).inc()

    def set_record_queue(self, size: int) -> None:
        self.record_queue.set(size)

    def frame_written(self, total_bytes: int) -> None:
        self.frames_recorded.inc()
        self.frames_bytes.set(total_bytes)

    def render(self) -> bytes:
        """The Prometheus text exposition of every metric."""
        return generate_latest(self.registry)
