"""``FeedbackService``: recorder, store, frames and metrics behind the feedback routes.

Built once per app in the lifespan (``FeedbackService.open(settings, metrics)``) and
handed to routes through a dependency. It translates between the wire schemas and the
store, decides what happens to a frame once its outcome is known, and keeps the
outcome metrics. Nothing in it blocks ``/v1/predict``: the route only calls
``recorder.submit``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from service import schemas
from service.feedback.database import is_sqlite, make_engine
from service.feedback.frames import FRAMES_SUBDIR, FrameHold, FrameStore
from service.feedback.recorder import AnswerRecorder, RecorderMetrics
from service.feedback.store import (
    OUTCOME_FAILURE,
    OUTCOME_SUCCESS,
    FeedbackInput,
    FeedbackRow,
    FeedbackStore,
    OutcomeCounts,
    StatsFilter,
    StatsResult,
)

logger = logging.getLogger(__name__)

#: Outcomes read back at start-up to seed the sliding success-rate gauge.
SEED_OUTCOMES = 1000


class OutcomeMetrics(RecorderMetrics, Protocol):
    def observe_outcome(self, name: str, version: str, policy: str, rank: int,
                        success: bool, *, count: bool = True) -> None: ...


def _record(row: FeedbackRow) -> schemas.FeedbackRecord:
    return schemas.FeedbackRecord(
        feedback_id=row.feedback_id, rank=row.rank, outcome=row.outcome,  # type: ignore[arg-type]
        reason=row.reason, vacuum=row.vacuum, robot=row.robot,  # type: ignore[arg-type]
        tried_at=row.tried_at, recorded_at=row.recorded_at,
    )


def _counts(counts: OutcomeCounts) -> dict[str, Any]:
    return {"total": counts.total, "successes": counts.successes,
            "success_rate": counts.success_rate}


def stats_response(result: StatsResult) -> schemas.FeedbackStats:
    """The wire form of ``FeedbackStore.stats``."""
    return schemas.FeedbackStats(
        **_counts(result.overall),
        by_model=[schemas.ModelOutcomeStats(name=c.key[0], version=c.key[1], policy=c.key[2],
                                            **_counts(c)) for c in result.by_model],
        by_policy=[schemas.PolicyOutcomeStats(policy=c.key[0], **_counts(c))
                   for c in result.by_policy],
        by_rank=[schemas.RankOutcomeStats(rank=int(c.key[0]), **_counts(c))
                 for c in result.by_rank],
    )


@dataclass
class FeedbackService:
    store: FeedbackStore
    recorder: AnswerRecorder
    frames: FrameStore | None
    hold: FrameHold | None
    metrics: OutcomeMetrics | None = None
    clock: Callable[[], datetime] = lambda: datetime.now(UTC)

    @classmethod
    def open(cls, settings: Any, metrics: OutcomeMetrics | None = None) -> FeedbackService:
        """Connect, migrate (a failure is logged; calls answer 503 until it works) and
        start the background writer."""
        url = settings.resolved_database_url()
        data_dir = Path(settings.data_dir)
        if is_sqlite(url) or settings.record_frames != "off":
            data_dir.mkdir(parents=True, exist_ok=True)
        engine = make_engine(url, timeout_s=settings.database_timeout_s)
        store = FeedbackStore(engine, retry_after_s=settings.retry_after_s)
        frames = None
        hold = None
        if settings.record_frames != "off":
            frames = FrameStore(data_dir / FRAMES_SUBDIR, settings.frames_max_bytes)
        if settings.record_frames == "failures":
            hold = FrameHold(settings.frame_hold_s, settings.frame_hold_bytes)
        recorder = AnswerRecorder(store, frames=frames, hold=hold, mode=settings.record_frames,
                                  max_pending=settings.record_queue,
                                  retry_s=float(settings.retry_after_s), metrics=metrics)
        service = cls(store, recorder, frames, hold, metrics)
        if store.migrate():
            service.seed_metrics()
        recorder.start()
        logger.info("feedback database %s, frames %s", engine.url.render_as_string(
            hide_password=True), settings.record_frames)
        return service

    def close(self, timeout_s: float = 5.0) -> None:
        self.recorder.close(timeout_s)
        self.store.close()

    def seed_metrics(self) -> None:
        """Fill the sliding success-rate windows from the latest recorded outcomes."""
        if self.metrics is None:
            return
        try:
            recent = self.store.recent_outcomes(SEED_OUTCOMES)
        except Exception as exc:  # the gauge only starts empty
            logger.warning("success-rate gauge not seeded: %s", exc)
            return
        for name, version, policy, rank, outcome in recent:
            self.metrics.observe_outcome(name, version, policy, rank,
                                         outcome == OUTCOME_SUCCESS, count=False)

    # ----------------------------------------------------------------- predict side

    def record(self, response: schemas.PredictResponse, options: schemas.PredictOptions,
               depth_m: np.ndarray | None, mask: np.ndarray | None) -> None:
        self.recorder.submit(response, options, depth_m, mask)

    # ----------------------------------------------------------------- feedback

    def report(self, body: schemas.FeedbackRequest) -> tuple[schemas.FeedbackResponse, bool]:
        """Record one try; (answer body, True when newly recorded)."""
        now = self.clock()
        self.recorder.materialize(body.request_id)
        entry = FeedbackInput(
            request_id=body.request_id, rank=body.rank, outcome=body.outcome,
            reason=body.reason, vacuum=body.vacuum, robot=body.robot,
            tried_at=body.tried_at or now,
        )
        result = self.store.add_feedback(entry, now)
        row = result.row
        if result.created:
            answer = result.answer
            if self.metrics is not None:
                self.metrics.observe_outcome(answer.model_name, answer.model_version,
                                             answer.policy, row.rank,
                                             row.outcome == OUTCOME_SUCCESS)
            if row.outcome == OUTCOME_FAILURE and answer.frame_file is None:
                self._keep_held_frame(row.request_id)
        response = schemas.FeedbackResponse(
            feedback_id=row.feedback_id, request_id=row.request_id, rank=row.rank,
            outcome=row.outcome, recorded_at=row.recorded_at,  # type: ignore[arg-type]
        )
        return response, result.created

    def _keep_held_frame(self, request_id: str) -> None:
        """``failures`` mode: write the held frame of a failed answer to disk."""
        if self.hold is None or self.frames is None:
            return
        held = self.hold.pop(request_id)
        if held is None:
            return
        answered_at, frame = held
        relative = self.frames.relative_name(request_id, answered_at)
        try:
            if not self.frames.write(relative, frame):
                return
            self.store.set_frame_file(request_id, relative)
        except Exception as exc:  # the feedback itself is recorded; the frame is extra
            logger.warning("frame of failed request %s not kept: %s", request_id, exc)
            return
        if self.metrics is not None:
            self.metrics.frame_written(self.frames.total_bytes)

    def stats(self, where: StatsFilter) -> schemas.FeedbackStats:
        return stats_response(self.store.stats(where))

    def answer(self, request_id: str) -> schemas.RecordedAnswer:
        self.recorder.materialize(request_id)
        row, feedback = self.store.get_answer(request_id)
        frame_file = row["frame_file"]
        return schemas.RecordedAnswer(
            grasps=row["grasps"], frame=row["answer_frame"],
            model=schemas.ModelRef(name=row["model_name"], version=row["model_version"],
                                   sha256=row["model_sha256"]),
            policy=row["policy"] or None, request_id=row["request_id"],
            timings_ms=row["timings_ms"], num_points=row["num_points"],
            warnings=row["warnings"], recorded_at=row["recorded_at"],
            request={**row["params"], "intrinsics": row["intrinsics"],
                     "camera_to_base": row["camera_to_base"]},
            feedback=[_record(r) for r in feedback],
            frame_recorded=self.frames is not None and self.frames.exists(frame_file)
            if frame_file else False,
        )
