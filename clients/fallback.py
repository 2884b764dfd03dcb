"""Walk the ranked grasps on the robot, asking the service again after failed picks.

A suction pick can fail for reasons the camera cannot see (a porous surface, an
object that slides). The helper tries grasps best first through the caller's
``try_pick(grasp) -> bool`` (the robot motion and the vacuum sensor); after a
failure it moves down the list, and when the list is used up (or, optionally, after
every failure) it predicts again with an ``exclude`` sphere around every failed
contact, so the service proposes somewhere else. With ``report=True`` every try is
also reported to the service (``POST /v1/feedback``), so its success rates and the
fine-tuning set see what the robot saw. The sync and async variants share
:class:`FallbackWalker`, which holds all the decisions.
"""

from __future__ import annotations

import inspect
import logging
from collections import deque
from collections.abc import Awaitable, Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from clients._core import as_exclude_regions
from clients.errors import GraspClientError
from clients.types import PredictResult
from service.schemas import ExcludeRegion, Grasp, Intrinsics

if TYPE_CHECKING:
    from clients.async_client import AsyncGraspClient
    from clients.sync_client import GraspClient

logger = logging.getLogger(__name__)

#: Metres around a failed contact in which the service may not propose again:
#: about a suction cup's diameter, so a retry does not land on the same patch.
DEFAULT_EXCLUDE_RADIUS_M = 0.02
#: Picks tried before giving up.
DEFAULT_MAX_PICK_ATTEMPTS = 10

StopReason = Literal["picked", "max_attempts", "max_requests", "no_grasps"]


@dataclass(frozen=True)
class PickAttempt:
    """One call of ``try_pick``: the grasp, whether it held, and which prediction gave it."""

    grasp: Grasp
    succeeded: bool
    request_index: int


@dataclass(frozen=True)
class FallbackOutcome:
    """How a fallback walk ended.

    Attributes:
        grasp: the grasp that succeeded, or ``None``.
        attempts: every pick tried, in order.
        requests: predictions made.
        reason: ``"picked"``, ``"max_attempts"``, ``"max_requests"`` or ``"no_grasps"``
            (the service had nothing left outside the excluded regions).
        exclude: the exclude regions of the last prediction (the caller's plus one
            per failed contact), ready for the next cycle.
        last_result: the last prediction, or ``None`` if none was made.
    """

    grasp: Grasp | None
    attempts: tuple[PickAttempt, ...]
    requests: int
    reason: StopReason
    exclude: tuple[ExcludeRegion, ...]
    last_result: PredictResult | None

    @property
    def succeeded(self) -> bool:
        return self.grasp is not None

    @property
    def failures(self) -> tuple[Grasp, ...]:
        """The grasps that were tried and did not hold, in order."""
        return tuple(a.grasp for a in self.attempts if not a.succeeded)


class FallbackWalker:
    """The decisions of a fallback walk, free of I/O.

    Loop: while :meth:`needs_prediction`, predict with :meth:`exclude_regions` and
    :meth:`accept` the result; take :meth:`next_grasp` (``None``: done, see
    :meth:`outcome`), try it and :meth:`record` whether it held.
    """

    def __init__(
        self,
        *,
        exclude_radius_m: float = DEFAULT_EXCLUDE_RADIUS_M,
        max_attempts: int = DEFAULT_MAX_PICK_ATTEMPTS,
        max_requests: int | None = None,
        reask_after_each_failure: bool = False,
        exclude: Iterable[Any] | None = None,
    ) -> None:
        if exclude_radius_m <= 0:
            raise ValueError("exclude_radius_m must be positive")
        if max_attempts < 1:
            raise ValueError("max_attempts must be at least 1")
        if max_requests is not None and max_requests < 1:
            raise ValueError("max_requests must be at least 1 or None")
        self.exclude_radius_m = exclude_radius_m
        self.max_attempts = max_attempts
        self.max_requests = max_requests
        self.reask_after_each_failure = reask_after_each_failure
        self._base_exclude = as_exclude_regions(exclude)
        self._failed_positions: list[np.ndarray] = []
        self._queue: deque[Grasp] = deque()
        self._attempts: list[PickAttempt] = []
        self._requests = 0
        self._last_result: PredictResult | None = None
        self._reason: StopReason | None = None
        self._success: Grasp | None = None

    @property
    def done(self) -> bool:
        return self._reason is not None

    @property
    def current_result(self) -> PredictResult | None:
        """The prediction the grasps now queued (and the one just taken) came from."""
        return self._last_result

    def needs_prediction(self) -> bool:
        """True when the queue is empty and another prediction is allowed."""
        if self.done or self._queue:
            return False
        if self.max_requests is not None and self._requests >= self.max_requests:
            self._reason = "max_requests"
            return False
        return True

    def exclude_regions(self) -> list[ExcludeRegion]:
        """The caller's regions plus a sphere around every failed contact."""
        failed = [
            ExcludeRegion(position=p.tolist(), radius=self.exclude_radius_m)
            for p in self._failed_positions
        ]
        return [*self._base_exclude, *failed]

    def _inside_failed_region(self, grasp: Grasp) -> bool:
        position = np.asarray(grasp.position, dtype=np.float64)
        return any(
            np.linalg.norm(position - p) < self.exclude_radius_m for p in self._failed_positions
        )

    def accept(self, result: PredictResult) -> None:
        """Queue a prediction's grasps, dropping any inside a failed region."""
        self._requests += 1
        self._last_result = result
        fresh = [g for g in result.grasps if not self._inside_failed_region(g)]
        if len(fresh) < len(result.grasps):
            # The service should have honoured `exclude`; never retry a failed spot anyway.
            logger.warning(
                "dropped %d grasps inside excluded regions (request %s)",
                len(result.grasps) - len(fresh),
                result.request_id,
            )
        self._queue = deque(fresh)
        if not fresh:
            self._reason = "no_grasps"

    def next_grasp(self) -> Grasp | None:
        """The next grasp to try, or ``None`` when the walk is over."""
        if self.done or not self._queue:
            return None
        return self._queue.popleft()

    def record(self, grasp: Grasp, succeeded: bool) -> None:
        """Record the result of trying ``grasp``."""
        self._attempts.append(PickAttempt(grasp, succeeded, self._requests - 1))
        if succeeded:
            self._success = grasp
            self._reason = "picked"
            return
        self._failed_positions.append(np.asarray(grasp.position, dtype=np.float64))
        if len(self._attempts) >= self.max_attempts:
            self._reason = "max_attempts"
        elif self.reask_after_each_failure:
            self._queue.clear()

    def outcome(self) -> FallbackOutcome:
        """The outcome so far (final once :meth:`next_grasp` returned ``None``)."""
        return FallbackOutcome(
            grasp=self._success,
            attempts=tuple(self._attempts),
            requests=self._requests,
            reason=self._reason or "no_grasps",
            exclude=tuple(self.exclude_regions()),
            last_result=self._last_result,
        )


def _split_options(options: Mapping[str, Any]) -> tuple[dict[str, Any], Any]:
    predict_options = dict(options)
    return predict_options, predict_options.pop("exclude", None)


def _start_walk(predict_options: dict[str, Any], exclude_radius_m: float, max_attempts: int,
                max_requests: int | None, reask_after_each_failure: bool
                ) -> tuple[dict[str, Any], FallbackWalker]:
    """The remaining predict options and a walker seeded with the caller's ``exclude``."""
    options, exclude = _split_options(predict_options)
    walker = FallbackWalker(exclude_radius_m=exclude_radius_m, max_attempts=max_attempts,
                            max_requests=max_requests,
                            reask_after_each_failure=reask_after_each_failure, exclude=exclude)
    return options, walker


def pick_with_fallback(
    client: GraspClient,
    depth: Any,
    intrinsics: Intrinsics | Mapping[str, Any],
    camera_to_base: Any = None,
    *,
    try_pick: Callable[[Grasp], bool],
    exclude_radius_m: float = DEFAULT_EXCLUDE_RADIUS_M,
    max_attempts: int = DEFAULT_MAX_PICK_ATTEMPTS,
    max_requests: int | None = None,
    reask_after_each_failure: bool = False,
    report: bool = False,
    robot: str | None = None,
    **predict_options: Any,
) -> FallbackOutcome:
    """Try ranked grasps until one holds, re-predicting around failures.

    Args:
        client: the service client.
        depth: (H, W) depth image, or a zero-argument callable returning a fresh frame
            for each prediction (a failed pick may have moved the objects).
        intrinsics, camera_to_base: as for ``GraspClient.predict``.
        try_pick: runs the pick of one grasp on the robot; True when the vacuum held.
        exclude_radius_m: radius of the exclude sphere around each failed contact,
            metres, in the response frame (the base frame when ``camera_to_base`` is set).
        max_attempts: picks tried at most.
        max_requests: predictions made at most (``None``: bounded by ``max_attempts``).
        reask_after_each_failure: predict again after every failure instead of walking
            the rest of the list first.
        report: report every try to the service (``client.report``); a report that
            fails is logged and the walk goes on (the pick matters more than the record).
        robot: the robot or cell name sent with each report.
        **predict_options: further ``predict`` options (``top_k``, ``exclude``, ...).
    """
    predict_options, walker = _start_walk(predict_options, exclude_radius_m, max_attempts,
                                          max_requests, reask_after_each_failure)
    while True:
        if walker.needs_prediction():
            frame = depth() if callable(depth) else depth
            walker.accept(
                client.predict(
                    frame,
                    intrinsics,
                    camera_to_base,
                    exclude=walker.exclude_regions(),
                    **predict_options,
                )
            )
        grasp = walker.next_grasp()
        if grasp is None:
            return walker.outcome()
        source = walker.current_result
        succeeded = bool(try_pick(grasp))
        walker.record(grasp, succeeded)
        if report and source is not None:
            try:
                client.report(source, grasp, success=succeeded, robot=robot)
            except GraspClientError as exc:
                _log_unreported(source, grasp, exc)


def _log_unreported(source: PredictResult, grasp: Grasp, exc: Exception) -> None:
    logger.warning("the try of rank %d of request %s was not reported: %s", grasp.rank,
                   source.request_id, exc)


async def _resolve(value: Any) -> Any:
    return await value if inspect.isawaitable(value) else value


async def apick_with_fallback(
    client: AsyncGraspClient,
    depth: Any,
    intrinsics: Intrinsics | Mapping[str, Any],
    camera_to_base: Any = None,
    *,
    try_pick: Callable[[Grasp], bool | Awaitable[bool]],
    exclude_radius_m: float = DEFAULT_EXCLUDE_RADIUS_M,
    max_attempts: int = DEFAULT_MAX_PICK_ATTEMPTS,
    max_requests: int | None = None,
    reask_after_each_failure: bool = False,
    report: bool = False,
    robot: str | None = None,
    **predict_options: Any,
) -> FallbackOutcome:
    """The async variant of :func:`pick_with_fallback`.

    ``try_pick`` and a callable ``depth`` may be plain functions or coroutines.
    """
    predict_options, walker = _start_walk(predict_options, exclude_radius_m, max_attempts,
                                          max_requests, reask_after_each_failure)
    while True:
        if walker.needs_prediction():
            frame = await _resolve(depth()) if callable(depth) else depth
            walker.accept(
                await client.predict(
                    frame,
                    intrinsics,
                    camera_to_base,
                    exclude=walker.exclude_regions(),
                    **predict_options,
                )
            )
        grasp = walker.next_grasp()
        if grasp is None:
            return walker.outcome()
        source = walker.current_result
        succeeded = bool(await _resolve(try_pick(grasp)))
        walker.record(grasp, succeeded)
        if report and source is not None:
            try:
                await client.report(source, grasp, success=succeeded, robot=robot)
            except GraspClientError as exc:
                _log_unreported(source, grasp, exc)
