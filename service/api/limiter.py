"""Backpressure: a bounded number of running inferences, a short bounded queue, deadlines.

A request that finds every slot busy waits in the queue; one that finds the queue full
too is refused at once with 503 ``overloaded`` and ``Retry-After``, so load beyond the
configured capacity never piles up in memory. A request whose deadline passes, while
queued or while its inference runs, gets 504 ``deadline_exceeded``; an inference that
overran keeps its slot until it really finishes, so the limiter never runs more work
than it admits.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from typing import TypeVar

from service.errors import GraspServiceError, ServiceUnavailableError

logger = logging.getLogger(__name__)

T = TypeVar("T")

CODE_OVERLOADED = "overloaded"


class DeadlineExceededError(GraspServiceError):
    """The request's deadline passed before its answer was ready (504)."""

    code = "deadline_exceeded"
    status_code = 504


class InferenceLimiter:
    """Runs jobs on ``max_inflight`` worker threads behind a queue of ``max_queue``.

    ``on_change(running, waiting)`` is called (under the lock) whenever either count
    changes, e.g. to publish gauges.
    """

    def __init__(
        self,
        max_inflight: int,
        max_queue: int,
        *,
        retry_after_s: float,
        on_change: Callable[[int, int], None] | None = None,
        on_reject: Callable[[str], None] | None = None,
    ) -> None:
        if max_inflight < 1 or max_queue < 0:
            raise ValueError("max_inflight must be >= 1 and max_queue >= 0")
        self.max_inflight = max_inflight
        self.max_queue = max_queue
        self._retry_after_s = retry_after_s
        self._on_change = on_change or (lambda running, waiting: None)
        self._on_reject = on_reject or (lambda reason: None)
        self._cond = threading.Condition()
        self._running = 0
        self._waiting = 0
        self._executor = ThreadPoolExecutor(max_workers=max_inflight,
                                            thread_name_prefix="inference")

    @property
    def running(self) -> int:
        """Jobs holding a slot now (including ones whose caller gave up)."""
        return self._running

    @property
    def waiting(self) -> int:
        """Callers waiting for a slot now."""
        return self._waiting

    def check_admission(self) -> None:
        """Refuse at once (503 ``overloaded``) when a new request could only be turned
        away later: every slot busy and the queue full. Called before a request body is
        read, so a saturated server does not buffer uploads it will refuse anyway."""
        with self._cond:
            if self._running >= self.max_inflight and self._waiting >= self.max_queue:
                raise self._overloaded()

    def _overloaded(self) -> ServiceUnavailableError:
        self._on_reject(CODE_OVERLOADED)
        return ServiceUnavailableError(
            f"the server is saturated ({self._running} inferences running, "
            f"{self._waiting} queued); retry later",
            retry_after_s=self._retry_after_s,
            code=CODE_OVERLOADED,
        )

    def run(self, job: Callable[[], T], deadline: float) -> T:
        """Run ``job`` in a slot and return its result, or raise by ``deadline``.

        ``deadline`` is a ``time.monotonic()`` instant. Raises
        ``ServiceUnavailableError(code='overloaded')`` at once when the queue is full,
        ``DeadlineExceededError`` when the deadline passes first; exceptions of
        ``job`` propagate unchanged.
        """
        self._acquire(deadline)
        try:
            future: Future[T] = self._executor.submit(job)
        except BaseException:
            self._release()
            raise
        future.add_done_callback(lambda _: self._release())
        try:
            return future.result(timeout=max(0.0, deadline - time.monotonic()))
        except FutureTimeout as exc:
            self._on_reject("deadline")
            raise DeadlineExceededError(
                "the inference did not finish within the request deadline"
            ) from exc

    def _acquire(self, deadline: float) -> None:
        with self._cond:
            if self._running < self.max_inflight and self._waiting == 0:
                self._take_slot()
                return
            if self._waiting >= self.max_queue:
                raise self._overloaded()
            self._waiting += 1
            self._on_change(self._running, self._waiting)
            try:
                while self._running >= self.max_inflight:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0.0:
                        self._on_reject("deadline")
                        raise DeadlineExceededError(
                            "the request deadline passed while waiting for an inference slot"
                        )
                    self._cond.wait(remaining)
            finally:
                self._waiting -= 1
                self._on_change(self._running, self._waiting)
            self._take_slot()

    def _take_slot(self) -> None:
        self._running += 1
        self._on_change(self._running, self._waiting)

    def _release(self) -> None:
        with self._cond:
            self._running -= 1
            self._on_change(self._running, self._waiting)
            self._cond.notify()

    def shutdown(self) -> None:
        """Wait for running jobs to finish, then stop the worker threads."""
        self._executor.shutdown(wait=True)
