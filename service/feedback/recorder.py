"""The background writer that records every ``/v1/predict`` answer.

``AnswerRecorder.submit`` is all the predict route does: it puts the answer in a
bounded in-memory queue and returns (a dictionary insert under a lock, microseconds).
One writer thread turns queued answers into rows and writes them in batches, one
transaction per batch, off the request path; with ``record_frames = all`` it also
writes their frame files, with ``failures`` it hands the frames to the ``FrameHold``.

When the queue is full (the database has been failing for a while), new answers are
not recorded and ``suction_grasp_answers_dropped_total{reason="queue_full"}`` counts
them; predict never waits for the database. While the database fails, the writer keeps
what it has and retries every ``retry_s`` seconds.

Feedback may arrive for an answer still in the queue (a robot that reports within
milliseconds): ``materialize(request_id)`` writes that one answer at once, in the
caller's thread, so feedback and ``GET /v1/requests/{id}`` always see every answer
given so far.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, Protocol

import numpy as np

from service import schemas
from service.errors import ServiceUnavailableError
from service.feedback.frames import Frame, FrameHold, FrameStore
from service.feedback.store import FeedbackStore

logger = logging.getLogger(__name__)

#: Answers written per transaction at most.
MAX_BATCH = 64
#: Options not kept in the ``params`` column: stored in their own columns, or images.
_OPTION_COLUMNS = frozenset({"intrinsics", "camera_to_base", "mask"})


class RecorderMetrics(Protocol):
    def answers_written(self, count: int) -> None: ...

    def answer_dropped(self, reason: str) -> None: ...

    def set_record_queue(self, size: int) -> None: ...

    def frame_written(self, total_bytes: int) -> None: ...


@dataclass
class PendingAnswer:
    """An answer waiting to be written, with what it was computed from."""

    response: schemas.PredictResponse
    options: schemas.PredictOptions
    answered_at: datetime
    frame: Frame | None
    claimed: bool = False
    #: Set once the frame was written or handed to the hold (a retry must not redo it).
    frame_handled: bool = False
    frame_file: str | None = None


def answer_row(pending: PendingAnswer) -> dict[str, Any]:
    """The ``answers`` row of a pending answer."""
    response = pending.response
    options = pending.options
    params = options.model_dump(mode="json", exclude=set(_OPTION_COLUMNS))
    params["mask"] = options.mask is not None
    return {
        "request_id": response.request_id,
        "recorded_at": pending.answered_at,
        "model_name": response.model.name,
        "model_version": response.model.version,
        "model_sha256": response.model.sha256,
        "policy": response.policy or "",
        "answer_frame": response.frame,
        "num_points": response.num_points,
        "num_grasps": len(response.grasps),
        "params": params,
        "intrinsics": options.intrinsics.model_dump(mode="json"),
        "camera_to_base": [list(map(float, row)) for row in options.camera_to_base],
        "grasps": [g.model_dump(mode="json") for g in response.grasps],
        "timings_ms": dict(response.timings_ms),
        "warnings": list(response.warnings),
    }


def frame_of(depth_m: np.ndarray, mask: np.ndarray | None,
             options: schemas.PredictOptions) -> Frame:
    """The frame of one request: depth, mask, camera matrix and extrinsics."""
    k = options.intrinsics
    K = np.array([[k.fx, k.skew, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]])
    return Frame(depth_m=depth_m, mask=mask, K=K,
                 T_base_cam=np.asarray(options.camera_to_base, dtype=np.float64))


class AnswerRecorder:
    """Bounded queue of answers and the thread that writes them.

    Args:
        store: where the rows go.
        frames: the frame files (``None`` when ``record_frames`` is off).
        hold: the in-memory hold of ``failures`` mode (``None`` otherwise).
        mode: ``"off"``, ``"failures"`` or ``"all"`` (what happens to frames).
        max_pending: answers queued at most; beyond it new answers are dropped.
        retry_s: wait between tries while the database fails.
        metrics: counters of what happened (optional).
    """

    def __init__(self, store: FeedbackStore, *, frames: FrameStore | None,
                 hold: FrameHold | None, mode: str, max_pending: int, retry_s: float,
                 metrics: RecorderMetrics | None = None,
                 clock: Callable[[], datetime] = lambda: datetime.now(UTC)) -> None:
        self.store = store
        self.frames = frames
        self.hold = hold
        self.mode = mode
        self.max_pending = max_pending
        self.retry_s = retry_s
        self.metrics = metrics
        self._clock = clock
        self._pending: OrderedDict[str, PendingAnswer] = OrderedDict()
        self._condition = threading.Condition()
        self._stopping = False
        self._thread: threading.Thread | None = None
        self.written = 0
        self.dropped = 0

    # ----------------------------------------------------------------- request path

    @property
    def wants_frames(self) -> bool:
        return self.mode != "off"

    def submit(self, response: schemas.PredictResponse, options: schemas.PredictOptions,
               depth_m: np.ndarray | None = None, mask: np.ndarray | None = None) -> bool:
        """Queue one answer; False when it was dropped (queue full, or stopping)."""
        frame = None
        if self.wants_frames and depth_m is not None:
            frame = frame_of(depth_m, mask, options)
        pending = PendingAnswer(response, options, self._clock(), frame)
        with self._condition:
            if self._stopping or len(self._pending) >= self.max_pending:
                reason = "stopping" if self._stopping else "queue_full"
                self.dropped += 1
                if self.metrics is not None:
                    self.metrics.answer_dropped(reason)
                return False
            if response.request_id in self._pending:
                self.dropped += 1
                if self.metrics is not None:
                    self.metrics.answer_dropped("duplicate_request_id")
                return False
            self._pending[response.request_id] = pending
            size = len(self._pending)
            self._condition.notify()
        if self.metrics is not None:
            self.metrics.set_record_queue(size)
        return True

    def pending_count(self) -> int:
        with self._condition:
            return len(self._pending)

    # ----------------------------------------------------------------- writing

    def _frame_file(self, pending: PendingAnswer) -> str | None:
        """Write (``all``) or hold (``failures``) the frame; the file name written."""
        if pending.frame is None:
            return None
        request_id = pending.response.request_id
        if self.mode == "failures" and self.hold is not None:
            self.hold.put(request_id, pending.answered_at, pending.frame)
            return None
        if self.mode == "all" and self.frames is not None:
            relative = self.frames.relative_name(request_id, pending.answered_at)
            try:
                written = self.frames.write(relative, pending.frame)
            except OSError as exc:
                logger.warning("frame of %s not recorded: %s", request_id, exc)
                return None
            if written and self.metrics is not None:
                self.metrics.frame_written(self.frames.total_bytes)
            return relative if written else None
        return None

    def _write(self, batch: list[PendingAnswer]) -> None:
        """Write a batch (raises ServiceUnavailableError while the database fails)."""
        for pending in batch:
            if not pending.frame_handled:
                pending.frame_file = self._frame_file(pending)
                pending.frame_handled = True
                pending.frame = None  # written, held, or not wanted: free the memory
        rows = []
        for pending in batch:
            row = answer_row(pending)
            row["frame_file"] = pending.frame_file
            rows.append(row)
        self.store.record_answers(rows)
        self.written += len(batch)
        if self.metrics is not None:
            self.metrics.answers_written(len(batch))

    def _finish(self, batch: list[PendingAnswer], ok: bool) -> None:
        with self._condition:
            for pending in batch:
                if ok:
                    self._pending.pop(pending.response.request_id, None)
                else:
                    pending.claimed = False
            size = len(self._pending)
            self._condition.notify_all()
        if self.metrics is not None:
            self.metrics.set_record_queue(size)

    def materialize(self, request_id: str, timeout_s: float = 10.0) -> None:
        """Make sure the answer ``request_id`` is in the database if it was given.

        Writes it now when it is still queued; waits when the writer is on it. Raises
        ``ServiceUnavailableError`` when the database cannot take it.
        """
        deadline = time.monotonic() + timeout_s
        with self._condition:
            while True:
                pending = self._pending.get(request_id)
                if pending is None:
                    return
                if not pending.claimed:
                    pending.claimed = True
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    raise self.store.unavailable("the answer is still being written")
                self._condition.wait(left)
        try:
            self._write([pending])
        except BaseException:
            self._finish([pending], ok=False)
            raise
        self._finish([pending], ok=True)

    def _claim_batch(self) -> list[PendingAnswer]:
        with self._condition:
            while not self._stopping and not any(not p.claimed for p in self._pending.values()):
                self._condition.wait()
            batch = []
            for pending in self._pending.values():
                if not pending.claimed:
                    pending.claimed = True
                    batch.append(pending)
                    if len(batch) >= MAX_BATCH:
                        break
            return batch

    def _run(self) -> None:
        while True:
            batch = self._claim_batch()
            if not batch:
                return  # stopping, nothing left
            try:
                self._write(batch)
            except ServiceUnavailableError as exc:
                self._finish(batch, ok=False)
                logger.warning("answers not recorded yet (%d waiting): %s",
                               self.pending_count(), exc.message)
                with self._condition:
                    if self._stopping:
                        return
                    self._condition.wait(self.retry_s)
                continue
            except Exception:
                logger.exception("recording %d answers failed; they are dropped", len(batch))
                self._finish(batch, ok=True)
                self.dropped += len(batch)
                if self.metrics is not None:
                    for _ in batch:
                        self.metrics.answer_dropped("error")
                continue
            self._finish(batch, ok=True)

    # ----------------------------------------------------------------- lifecycle

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="answer-recorder", daemon=True)
        self._thread.start()

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop taking answers, write what is queued (for at most ``timeout_s``), stop."""
        with self._condition:
            self._stopping = True
            self._condition.notify_all()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                logger.warning("stopped with %d answers not recorded", self.pending_count())
