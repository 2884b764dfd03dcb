"""Reads and writes of recorded answers and feedback: one transaction per call.

``FeedbackStore`` turns database failures into domain exceptions: a database that is
down, locked past the timeout, full or not migrated yet is a
``ServiceUnavailableError`` (503 with ``Retry-After``, code ``database_unavailable``);
an unknown request id is ``UnknownRequestError`` (404); a rank the answer did not have
is ``InvalidFieldError`` (422); another outcome for the same request id and rank is
``ConflictError`` (409). An exact repeat of a recorded outcome is not an error: it
gives back the row recorded first, so a robot may resend after a lost answer.
"""

from __future__ import annotations

import logging
import uuid
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import Connection, Engine, and_, case, func, insert, select, update
from sqlalchemy import exc as sa_exc

from service.errors import (
    ConflictError,
    InvalidFieldError,
    ServiceUnavailableError,
    UnknownRequestError,
)
from service.feedback import tables
from service.feedback.database import migrate

logger = logging.getLogger(__name__)

CODE_DATABASE_UNAVAILABLE = "database_unavailable"
OUTCOME_SUCCESS = "success"
OUTCOME_FAILURE = "failure"


@dataclass(frozen=True)
class FeedbackInput:
    """One reported try, validated (``service.schemas.FeedbackRequest`` in domain form)."""

    request_id: str
    rank: int
    outcome: str
    reason: str | None
    vacuum: float | None
    robot: str | None
    tried_at: datetime


@dataclass(frozen=True)
class FeedbackRow:
    """A recorded feedback row."""

    feedback_id: str
    request_id: str
    rank: int
    outcome: str
    reason: str | None
    vacuum: float | None
    robot: str | None
    tried_at: datetime
    recorded_at: datetime


@dataclass(frozen=True)
class AnswerSummary:
    """What feedback needs to know of the answer it is about."""

    request_id: str
    model_name: str
    model_version: str
    policy: str
    num_grasps: int
    frame_file: str | None


@dataclass(frozen=True)
class FeedbackResult:
    """The outcome of ``add_feedback``: the row and whether this call created it."""

    row: FeedbackRow
    created: bool
    answer: AnswerSummary


@dataclass(frozen=True)
class OutcomeCounts:
    """Tries and successes of one group of ``stats``."""

    total: int
    successes: int
    key: tuple[Any, ...] = ()

    @property
    def success_rate(self) -> float | None:
        return self.successes / self.total if self.total else None


@dataclass(frozen=True)
class StatsResult:
    overall: OutcomeCounts
    by_model: list[OutcomeCounts]  # key: (name, version, policy)
    by_policy: list[OutcomeCounts]  # key: (policy,)
    by_rank: list[OutcomeCounts]  # key: (rank,)


@dataclass(frozen=True)
class StatsFilter:
    since: datetime | None = None
    until: datetime | None = None
    model: str | None = None
    version: str | None = None
    policy: str | None = None


def new_feedback_id() -> str:
    return uuid.uuid4().hex


def _row(mapping: Any) -> FeedbackRow:
    return FeedbackRow(
        feedback_id=mapping["feedback_id"], request_id=mapping["request_id"],
        rank=int(mapping["rank"]), outcome=mapping["outcome"], reason=mapping["reason"],
        vacuum=mapping["vacuum"], robot=mapping["robot"], tried_at=mapping["tried_at"],
        recorded_at=mapping["recorded_at"],
    )


def insert_ignoring_duplicates(connection: Connection, rows: Sequence[Mapping[str, Any]]) -> int:
    """Insert answer rows, skipping request ids already recorded; returns rows written."""
    if not rows:
        return 0
    dialect = connection.dialect.name
    statement: Any
    if dialect == "sqlite":
        from sqlalchemy.dialects.sqlite import insert as sqlite_insert

        statement = sqlite_insert(tables.answers).on_conflict_do_nothing(
            index_elements=["request_id"])
    elif dialect == "postgresql":
        from sqlalchemy.dialects.postgresql import insert as pg_insert

        statement = pg_insert(tables.answers).on_conflict_do_nothing(
            index_elements=["request_id"])
    else:  # pragma: no cover - other backends: one row at a time
        written = 0
        for row in rows:
            exists = connection.execute(select(tables.answers.c.request_id).where(
                tables.answers.c.request_id == row["request_id"])).first()
            if exists is None:
                connection.execute(insert(tables.answers), [dict(row)])
                written += 1
        return written
    # RETURNING counts the rows written (rowcount of an executemany is unreliable).
    result = connection.execute(statement.returning(tables.answers.c.request_id),
                                [dict(r) for r in rows])
    return len(result.all())


class FeedbackStore:
    """The database behind feedback, over one engine.

    Args:
        engine: from ``service.feedback.database.make_engine``.
        retry_after_s: ``Retry-After`` of the 503 answers while the database fails.
    """

    def __init__(self, engine: Engine, *, retry_after_s: float = 1.0) -> None:
        self.engine = engine
        self.retry_after_s = retry_after_s
        self.migrated = False
        self.last_error: str | None = None

    # ----------------------------------------------------------------- lifecycle

    def migrate(self) -> bool:
        """Run the migrations; True when the schema is ready. Failures are logged and
        kept in ``last_error``; call again later."""
        try:
            migrate(self.engine)
        except (sa_exc.SQLAlchemyError, OSError) as exc:
            self.last_error = f"{type(exc).__name__}: {exc}".splitlines()[0]
            logger.error("feedback database not ready: %s", self.last_error)
            return False
        self.migrated = True
        self.last_error = None
        return True

    def close(self) -> None:
        self.engine.dispose()

    def unavailable(self, reason: str) -> ServiceUnavailableError:
        return ServiceUnavailableError(
            f"the feedback database cannot take the call right now ({reason}); retry later",
            retry_after_s=self.retry_after_s, code=CODE_DATABASE_UNAVAILABLE,
        )

    @contextmanager
    def _connection(self, *, write: bool) -> Iterator[Connection]:
        """A connection in a transaction (committed on success); database failures
        become 503s. Integrity errors are the caller's to handle."""
        if not self.migrated and not self.migrate():
            raise self.unavailable("not migrated")
        try:
            with self.engine.begin() as connection:
                yield connection
        except sa_exc.IntegrityError:
            raise
        except (sa_exc.OperationalError, sa_exc.InterfaceError, sa_exc.TimeoutError) as exc:
            reason = str(getattr(exc, "orig", exc) or type(exc).__name__).splitlines()[0]
            logger.warning("feedback database %s failed: %s", "write" if write else "read",
                           reason)
            raise self.unavailable(reason[:200]) from exc
        except sa_exc.DBAPIError as exc:
            if exc.connection_invalidated:
                raise self.unavailable("connection lost") from exc
            raise

    # ----------------------------------------------------------------- answers

    def record_answers(self, rows: Sequence[Mapping[str, Any]]) -> int:
        """Insert answer rows (from ``recorder.answer_row``); duplicates are skipped."""
        with self._connection(write=True) as connection:
            return insert_ignoring_duplicates(connection, rows)

    def set_frame_file(self, request_id: str, frame_file: str) -> None:
        with self._connection(write=True) as connection:
            connection.execute(update(tables.answers)
                               .where(tables.answers.c.request_id == request_id)
                               .values(frame_file=frame_file))

    def get_answer(self, request_id: str) -> tuple[dict[str, Any], list[FeedbackRow]]:
        """The recorded answer row and its feedback (rank order); 404 when unknown."""
        with self._connection(write=False) as connection:
            answer = connection.execute(select(tables.answers).where(
                tables.answers.c.request_id == request_id)).mappings().first()
            if answer is None:
                raise UnknownRequestError(f"no answer was recorded under request id "
                                          f"{request_id!r}", field="request_id")
            rows = connection.execute(
                select(tables.feedback).where(tables.feedback.c.request_id == request_id)
                .order_by(tables.feedback.c.rank)).mappings().all()
        return dict(answer), [_row(r) for r in rows]

    def tried_request_ids(self, since: datetime | None = None) -> list[str]:
        """Request ids of the answers that kept a frame and have at least one reported
        try (answered at or after ``since``), oldest first: what a fine-tuning set is
        made of."""
        a, f = tables.answers.c, tables.feedback.c
        query = (select(a.request_id).where(a.frame_file.is_not(None))
                 .where(select(f.id).where(f.request_id == a.request_id).exists())
                 .order_by(a.recorded_at, a.request_id))
        if since is not None:
            query = query.where(a.recorded_at >= since)
        with self._connection(write=False) as connection:
            return [row[0] for row in connection.execute(query)]

    # ----------------------------------------------------------------- feedback

    def _summary(self, connection: Connection, request_id: str) -> AnswerSummary:
        a = tables.answers.c
        found = connection.execute(
            select(a.request_id, a.model_name, a.model_version, a.policy, a.num_grasps,
                   a.frame_file).where(a.request_id == request_id)).first()
        if found is None:
            raise UnknownRequestError(
                f"no /v1/predict answer was recorded under request id {request_id!r}",
                field="request_id")
        return AnswerSummary(*found)

    def _existing(self, connection: Connection, request_id: str, rank: int) -> FeedbackRow | None:
        f = tables.feedback.c
        found = connection.execute(select(tables.feedback).where(
            and_(f.request_id == request_id, f.rank == rank))).mappings().first()
        return None if found is None else _row(found)

    @staticmethod
    def _repeat_or_conflict(existing: FeedbackRow, entry: FeedbackInput) -> FeedbackRow:
        if existing.outcome != entry.outcome:
            raise ConflictError(
                f"request {entry.request_id!r} rank {entry.rank} already has outcome "
                f"{existing.outcome!r} (feedback {existing.feedback_id}); "
                f"{entry.outcome!r} contradicts it", field="outcome")
        return existing

    def add_feedback(self, entry: FeedbackInput, recorded_at: datetime) -> FeedbackResult:
        """Record one try. See the module docstring for the answers."""
        try:
            with self._connection(write=True) as connection:
                answer = self._summary(connection, entry.request_id)
                if entry.rank >= answer.num_grasps:
                    raise InvalidFieldError(
                        f"the answer to request {entry.request_id!r} had "
                        f"{answer.num_grasps} grasp(s) (ranks 0..{answer.num_grasps - 1}), "
                        f"got {entry.rank}", field="rank")
                existing = self._existing(connection, entry.request_id, entry.rank)
                if existing is not None:
                    return FeedbackResult(self._repeat_or_conflict(existing, entry), False,
                                          answer)
                row = FeedbackRow(
                    feedback_id=new_feedback_id(), request_id=entry.request_id,
                    rank=entry.rank, outcome=entry.outcome, reason=entry.reason,
                    vacuum=entry.vacuum, robot=entry.robot, tried_at=entry.tried_at,
                    recorded_at=recorded_at,
                )
                connection.execute(insert(tables.feedback), [row.__dict__])
                return FeedbackResult(row, True, answer)
        except sa_exc.IntegrityError:
            # Another call recorded the same (request id, rank) between our read and write.
            with self._connection(write=False) as connection:
                answer = self._summary(connection, entry.request_id)
                existing = self._existing(connection, entry.request_id, entry.rank)
            if existing is None:
                raise
            return FeedbackResult(self._repeat_or_conflict(existing, entry), False, answer)

    def recent_outcomes(self, limit: int) -> list[tuple[str, str, str, int, str]]:
        """The last ``limit`` outcomes, oldest first: (name, version, policy, rank, outcome)."""
        a, f = tables.answers.c, tables.feedback.c
        with self._connection(write=False) as connection:
            rows = connection.execute(
                select(a.model_name, a.model_version, a.policy, f.rank, f.outcome)
                .join(tables.answers, a.request_id == f.request_id)
                .order_by(f.id.desc()).limit(limit)).all()
        return [(r[0], r[1], r[2], int(r[3]), r[4]) for r in reversed(rows)]

    # ----------------------------------------------------------------- stats

    def stats(self, where: StatsFilter) -> StatsResult:
        """Success counts over the feedback matching ``where`` (``tried_at`` window)."""
        a, f = tables.answers.c, tables.feedback.c
        conditions = []
        if where.since is not None:
            conditions.append(f.tried_at >= where.since)
        if where.until is not None:
            conditions.append(f.tried_at < where.until)
        if where.model is not None:
            conditions.append(a.model_name == where.model)
        if where.version is not None:
            conditions.append(a.model_version == where.version)
        if where.policy is not None:
            conditions.append(a.policy == where.policy)
        successes = func.coalesce(func.sum(case((f.outcome == OUTCOME_SUCCESS, 1), else_=0)), 0)
        total = func.count(f.id)

        def grouped(connection: Connection, *columns: Any) -> list[OutcomeCounts]:
            query = (select(*columns, total, successes)
                     .select_from(tables.feedback.join(tables.answers,
                                                       a.request_id == f.request_id))
                     .where(and_(True, *conditions)))
            if columns:
                query = query.group_by(*columns).order_by(*columns)
            width = len(columns)
            return [OutcomeCounts(int(r[width]), int(r[width + 1]), tuple(r[:width]))
                    for r in connection.execute(query).all()]

        with self._connection(write=False) as connection:
            (overall,) = grouped(connection)
            by_model = grouped(connection, a.model_name, a.model_version, a.policy)
            by_policy = grouped(connection, a.policy)
            by_rank = grouped(connection, f.rank)
        return StatsResult(overall, by_model, by_policy, by_rank)
