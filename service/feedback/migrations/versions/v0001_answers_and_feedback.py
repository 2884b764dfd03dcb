"""Recorded answers and their pick-outcome feedback.

Revision ID: 0001
Revises:
Create Date: 2026-01-01
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from service.feedback.tables import UTCDateTime

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "answers",
        sa.Column("request_id", sa.String(128), nullable=False),
        sa.Column("recorded_at", UTCDateTime(), nullable=False),
        sa.Column("model_name", sa.String(200), nullable=False),
        sa.Column("model_version", sa.String(100), nullable=False),
        sa.Column("model_sha256", sa.String(64), nullable=False),
        sa.Column("policy", sa.String(16), nullable=False),
        sa.Column("answer_frame", sa.String(8), nullable=False),
        sa.Column("num_points", sa.Integer(), nullable=True),
        sa.Column("num_grasps", sa.Integer(), nullable=False),
        sa.Column("params", sa.JSON(), nullable=False),
        sa.Column("intrinsics", sa.JSON(), nullable=False),
        sa.Column("camera_to_base", sa.JSON(), nullable=False),
        sa.Column("grasps", sa.JSON(), nullable=False),
        sa.Column("timings_ms", sa.JSON(), nullable=False),
        sa.Column("warnings", sa.JSON(), nullable=False),
        sa.Column("frame_file", sa.String(300), nullable=True),
        sa.PrimaryKeyConstraint("request_id", name="pk_answers"),
    )
    op.create_index("ix_answers_recorded_at", "answers", ["recorded_at"])
    op.create_table(
        "feedback",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("feedback_id", sa.String(32), nullable=False),
        sa.Column("request_id", sa.String(128), nullable=False),
        sa.Column("rank", sa.Integer(), nullable=False),
        sa.Column("outcome", sa.String(8), nullable=False),
        sa.Column("reason", sa.String(16), nullable=True),
        sa.Column("vacuum", sa.Float(), nullable=True),
        sa.Column("robot", sa.String(200), nullable=True),
        sa.Column("tried_at", UTCDateTime(), nullable=False),
        sa.Column("recorded_at", UTCDateTime(), nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_feedback"),
        sa.ForeignKeyConstraint(["request_id"], ["answers.request_id"], ondelete="CASCADE",
                                name="fk_feedback_request_id_answers"),
        sa.UniqueConstraint("feedback_id", name="uq_feedback_feedback_id"),
        sa.UniqueConstraint("request_id", "rank", name="uq_feedback_request_id_rank"),
    )
    op.create_index("ix_feedback_tried_at", "feedback", ["tried_at"])


def downgrade() -> None:
    op.drop_index("ix_feedback_tried_at", table_name="feedback")
    op.drop_table("feedback")
    op.drop_index("ix_answers_recorded_at", table_name="answers")
    op.drop_table("answers")
