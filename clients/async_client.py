"""``AsyncGraspClient``: the async shell over ``httpx.AsyncClient`` (asyncio or trio, via anyio).

All decisions (request body, headers, error mapping, retry schedule) live in
``clients._core``; this module only sends, sleeps and closes, awaiting each.
"""

from __future__ import annotations

import datetime
import functools
import logging
import os
import time
from collections.abc import Awaitable, Callable, Iterable, Mapping
from types import TracebackType
from typing import Any, Literal, Unpack

import anyio
import anyio.to_thread
import httpx
import numpy as np

from clients import _core
from clients.errors import APIConnectionError
from clients.types import PredictResult
from service.schemas import (
    FailureReason,
    FeedbackResponse,
    FeedbackStats,
    Grasp,
    HealthResponse,
    Intrinsics,
    ModelsResponse,
    PredictResponse,
    RecordedAnswer,
    ScoreResponse,
)

logger = logging.getLogger(__name__)


class AsyncGraspClient:
    """Async client of the grasp service; the same API as ``GraspClient``, awaited.

    Args:
        base_url: service root, e.g. ``"http://robot-pc:8000"``; default
            ``$SUCTION_GRASP_URL`` or ``http://127.0.0.1:8000``.
        api_key: sent as ``Authorization: Bearer <key>``; default ``$SUCTION_GRASP_API_KEY``.
        timeout: seconds per attempt (or an ``httpx.Timeout``); the overall budget
            across retries is ``retry.total_timeout_s``.
        retry: the retry policy; ``clients.NO_RETRIES`` disables retries.
        headers: extra headers sent with every request.
        transport: an ``httpx.AsyncBaseTransport`` to send through instead of the network
            (``httpx.MockTransport`` in tests, ``httpx.ASGITransport`` for in-process apps).
        rng: generator for the backoff jitter.
        sleep, clock: how to wait and read monotonic time (simulated time in tests).

    Use as an async context manager, or await :meth:`aclose`.
    """

    def __init__(
        self,
        base_url: str | None = None,
        *,
        api_key: str | None = None,
        timeout: float | httpx.Timeout | None = _core.DEFAULT_TIMEOUT_S,
        retry: _core.RetryPolicy | None = None,
        headers: Mapping[str, str] | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
        rng: np.random.Generator | None = None,
        sleep: Callable[[float], Awaitable[None]] = anyio.sleep,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = _core.ClientConfig.resolve(
            base_url, api_key, timeout, retry, headers, os.environ
        )
        self._rng = _core.default_rng(rng)
        self._sleep = sleep
        self._clock = clock
        self._http = httpx.AsyncClient(
            base_url=self.config.base_url, timeout=self.config.timeout, transport=transport
        )

    # ----------------------------------------------------------------- lifecycle

    async def aclose(self) -> None:
        """Close the connection pool."""
        await self._http.aclose()

    async def __aenter__(self) -> AsyncGraspClient:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.aclose()

    # ----------------------------------------------------------------- sending

    async def _send(
        self,
        method: str,
        path: str,
        *,
        content: bytes | None = None,
        request_id: str | None = None,
        retry: bool = True,
    ) -> httpx.Response:
        policy = self.config.retry if retry else _core.NO_RETRIES
        state = _core.RetryState(policy, self._rng, self._clock)
        headers = self.config.request_headers(request_id, json_body=content is not None)
        url = self.config.url(path)
        while True:
            state.start_attempt()
            try:
                response = await self._http.request(
                    method,
                    path,
                    content=content,
                    headers=headers,
                    timeout=state.attempt_timeout(self.config.timeout),
                )
            except httpx.TransportError as exc:
                delay = state.delay_after_exception(exc)
                if delay is None:
                    raise _core.connection_error(exc, url) from exc
                reason = type(exc).__name__
            else:
                if response.is_success:
                    return response
                delay = state.delay_after_response(response)
                if delay is None:
                    return response
                reason = str(response.status_code)
            logger.info(
                "retrying %s %s after %s (attempt %d of %d) in %.2f s",
                method,
                url,
                reason,
                state.attempts,
                policy.max_attempts,
                delay,
            )
            await self._sleep(delay)

    # ----------------------------------------------------------------- endpoints

    async def predict(
        self,
        depth: Any,
        intrinsics: Intrinsics | Mapping[str, Any],
        camera_to_base: Any = None,
        *,
        request_id: str | None = None,
        **options: Unpack[_core.PredictKwargs],
    ) -> PredictResult:
        """Ranked suction grasps for one depth frame.

        Args:
            depth: (H, W) depth, uint16 with ``scale`` metres per unit (default mm) or
                float metres.
            intrinsics: pinhole intrinsics (see ``clients.intrinsics``).
            camera_to_base: (4, 4) T with p_base = T @ p_camera; ``None``: answer in
                the camera frame.
            request_id: sent as ``X-Request-ID``; the service echoes it.
            **options: ``top_k``, ``policy``, ``model``, ``mask``, ``workspace``,
                ``depth_range``, ``min_separation``, ``exclude``,
                ``max_approach_angle_deg``, ``approach_axis``, ``cup_radius``,
                ``encoding``, ``scale`` (see ``_core.build_predict_request``).

        Returns:
            The ranked grasps, best first; empty (with a warning) when nothing is
            graspable.

        Raises:
            ValueError: the request is invalid before sending.
            APIError: a subclass per status (``ValidationError`` for 422, ...).
            APIConnectionError: the service could not be reached, after retries.
        """
        # Encoding a frame takes milliseconds of CPU; keep it off the event loop.
        body = await anyio.to_thread.run_sync(
            functools.partial(
                _core.encode_predict_body, depth, intrinsics, camera_to_base, **options
            )
        )
        response = await self._send("POST", _core.PREDICT_PATH, content=body, request_id=request_id)
        return _core.parse_predict_response(_core.checked(response))

    async def score(
        self,
        depth: Any,
        intrinsics: Intrinsics | Mapping[str, Any],
        camera_to_base: Any = None,
        points: Iterable[Any] | None = None,
        *,
        request_id: str | None = None,
        **options: Unpack[_core.ScoreKwargs],
    ) -> ScoreResponse:
        """How good is a suction at each given point (``POST /v1/score``).

        Args:
            depth, intrinsics, camera_to_base: the frame, as for ``predict``.
            points: :class:`~service.schemas.ScorePoint` or mappings (``pixel`` or
                ``position``, optionally ``approach``); or use ``pixels=`` (M, 2) /
                ``positions=`` (M, 3) in the answer's frame, with ``approaches=`` (M, 3).
            **options: ``model``, ``mask``, ``workspace``, ``depth_range``,
                ``cup_radius``, ``include_scene``, ``encoding``, ``scale``.

        Returns:
            One entry per query, in order: the contact scored, seal, wrench, quality,
            collision, instance, and the learned ``score`` (None without a scorer);
            ``valid`` False with a ``reason`` for a query off every surface.
        """
        body = await anyio.to_thread.run_sync(
            functools.partial(
                _core.encode_score_body, depth, intrinsics, camera_to_base, points, **options
            )
        )
        response = await self._send("POST", _core.SCORE_PATH, content=body, request_id=request_id)
        return _core.parse_score_response(_core.checked(response))

    async def health(self) -> HealthResponse:
        """``GET /healthz``: the process is alive."""
        return _core.parse_model(
            _core.checked(await self._send("GET", _core.HEALTH_PATH)), HealthResponse
        )

    async def ready(self) -> bool:
        """``GET /readyz`` once, without retries: can the service answer its default policy?"""
        return _core.readiness_from_response(await self._send("GET", _core.READY_PATH, retry=False))

    async def wait_until_ready(
        self, timeout_s: float, *, poll_interval_s: float = _core.DEFAULT_READY_POLL_S
    ) -> bool:
        """Poll :meth:`ready` until it is True or ``timeout_s`` passed; unreachable = not ready."""
        deadline = self._clock() + timeout_s
        while True:
            try:
                if await self.ready():
                    return True
            except APIConnectionError:
                logger.debug("service at %s not reachable yet", self.config.base_url)
            if self._clock() + poll_interval_s > deadline:
                return False
            await self._sleep(poll_interval_s)

    async def models(self) -> ModelsResponse:
        """``GET /v1/models``: the loaded models and the default policy."""
        return _core.parse_model(
            _core.checked(await self._send("GET", _core.MODELS_PATH)), ModelsResponse
        )

    async def report(
        self,
        result: PredictResult | PredictResponse | str,
        rank: int | Grasp,
        *,
        success: bool | None = None,
        outcome: Literal["success", "failure"] | None = None,
        reason: FailureReason | None = None,
        vacuum: float | None = None,
        robot: str | None = None,
        tried_at: datetime.datetime | None = None,
    ) -> FeedbackResponse:
        """``POST /v1/feedback``: what happened when grasp ``rank`` of ``result`` was tried.

        Args:
            result: the prediction (or its request id) the grasp came from.
            rank: the grasp's rank, or the grasp itself.
            success: whether the pick held (or ``outcome="success"``/``"failure"``).
            reason: for a failure, ``"no_seal"``, ``"dropped"``, ``"collision"``,
                ``"unreachable"`` or ``"other"``.
            vacuum, robot, tried_at: the vacuum reading, the robot or cell, the time
                of the try (default: when the service receives the report).

        An exact repeat is answered like the first report, so the call is retried after
        connection errors and 503 like predict.

        Raises:
            NotFoundError: (``code == "unknown_request"``) no answer under that id.
            ConflictError: another outcome was already reported for that grasp.
            ValidationError: e.g. a rank the answer did not have.
        """
        body = _core.serialize_feedback(_core.build_feedback_request(
            result, rank, success=success, outcome=outcome, reason=reason, vacuum=vacuum,
            robot=robot, tried_at=tried_at))
        response = await self._send("POST", _core.FEEDBACK_PATH, content=body)
        return _core.parse_model(_core.checked(response), FeedbackResponse)

    async def feedback_stats(
        self,
        *,
        since: datetime.datetime | None = None,
        until: datetime.datetime | None = None,
        model: str | None = None,
        version: str | None = None,
        policy: Literal["learned", "analytic"] | None = None,
    ) -> FeedbackStats:
        """``GET /v1/feedback/stats``: success rates overall, by model, policy and rank."""
        path = _core.feedback_stats_path(since=since, until=until, model=model,
                                         version=version, policy=policy)
        return _core.parse_model(_core.checked(await self._send("GET", path)), FeedbackStats)

    async def recorded(self, request_id: str) -> RecordedAnswer:
        """``GET /v1/requests/{request_id}``: the recorded answer and its feedback."""
        path = _core.recorded_answer_path(request_id)
        return _core.parse_model(_core.checked(await self._send("GET", path)), RecordedAnswer)
