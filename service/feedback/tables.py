"""The database schema of recorded answers and their feedback (SQLAlchemy 2 Core).

Two tables: ``answers``, one row per ``/v1/predict`` answer keyed by its request id,
and ``feedback``, one row per (request id, rank) that a robot reported on. Times are
stored as naive UTC on every backend (``UTCDateTime``), so SQLite and PostgreSQL give
back the same values. The migrations in ``service/feedback/migrations`` create exactly
these tables; ``tests/service/feedback`` checks that they agree.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    Column,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    MetaData,
    String,
    Table,
    UniqueConstraint,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.types import TypeDecorator

#: Longest request id accepted (``service.api.context`` echoes at most 128 characters).
MAX_REQUEST_ID_LENGTH = 128
MAX_NAME_LENGTH = 200
MAX_VERSION_LENGTH = 100
SHA256_HEX_LENGTH = 64
MAX_ROBOT_LENGTH = 200
MAX_FRAME_FILE_LENGTH = 300
FEEDBACK_ID_LENGTH = 32

metadata = MetaData(
    naming_convention={
        "ix": "ix_%(table_name)s_%(column_0_name)s",
        "uq": "uq_%(table_name)s_%(column_0_N_name)s",
        "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
        "pk": "pk_%(table_name)s",
    }
)


class UTCDateTime(TypeDecorator[datetime]):
    """An aware datetime in, stored as naive UTC, an aware UTC datetime out."""

    impl = DateTime(timezone=False)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> Any:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("UTCDateTime needs an aware datetime")
        return value.astimezone(UTC).replace(tzinfo=None)

    def process_result_value(self, value: Any, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC)


answers = Table(
    "answers",
    metadata,
    Column("request_id", String(MAX_REQUEST_ID_LENGTH), primary_key=True),
    Column("recorded_at", UTCDateTime(), nullable=False, index=True),
    Column("model_name", String(MAX_NAME_LENGTH), nullable=False),
    Column("model_version", String(MAX_VERSION_LENGTH), nullable=False),
    Column("model_sha256", String(SHA256_HEX_LENGTH), nullable=False),
    Column("policy", String(16), nullable=False),
    Column("answer_frame", String(8), nullable=False),
    Column("num_points", Integer, nullable=True),
    Column("num_grasps", Integer, nullable=False),
    # The request's options except intrinsics, camera_to_base and the mask image.
    Column("params", JSON, nullable=False),
    Column("intrinsics", JSON, nullable=False),
    Column("camera_to_base", JSON, nullable=False),
    Column("grasps", JSON, nullable=False),
    Column("timings_ms", JSON, nullable=False),
    Column("warnings", JSON, nullable=False),
    # Path of the recorded depth frame, relative to the frames directory.
    Column("frame_file", String(MAX_FRAME_FILE_LENGTH), nullable=True),
)

feedback = Table(
    "feedback",
    metadata,
    Column("id", Integer, primary_key=True, autoincrement=True),
    Column("feedback_id", String(FEEDBACK_ID_LENGTH), nullable=False, unique=True),
    Column(
        "request_id",
        String(MAX_REQUEST_ID_LENGTH),
        ForeignKey("answers.request_id", ondelete="CASCADE"),
        nullable=False,
    ),
    Column("rank", Integer, nullable=False),
    Column("outcome", String(8), nullable=False),
    Column("reason", String(16), nullable=True),
    Column("vacuum", Float, nullable=True),
    Column("robot", String(MAX_ROBOT_LENGTH), nullable=True),
    Column("tried_at", UTCDateTime(), nullable=False, index=True),
    Column("recorded_at", UTCDateTime(), nullable=False),
    UniqueConstraint("request_id", "rank"),
)
