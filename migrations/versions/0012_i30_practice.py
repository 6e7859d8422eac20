"""practice answers

Revision ID: 0012_i30_practice
Revises: 0011_i26_person_links

`practice_answers` holds each worker's first answer to each practice item of a project (`config.practice`),
so the practice score is the server's, not what a page re-sends: one row per worker and item (the item
named by a digest of its payload and expected answer, so editing an item asks it again).
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from app.db_types import JSONType, UTCDateTime  # noqa: E402

revision = "0012_i30_practice"
down_revision = "0011_i26_person_links"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "practice_answers",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("project_id", sa.Integer, sa.ForeignKey("projects.id"), nullable=False),
        sa.Column("worker_id", sa.Integer, sa.ForeignKey("workers.id"), nullable=False),
        sa.Column("session_id", sa.Integer, sa.ForeignKey("worker_sessions.id"), nullable=False),
        sa.Column("item_key", sa.String(32), nullable=False),
        sa.Column("item_index", sa.Integer, nullable=False),
        sa.Column("answer", JSONType, nullable=False),
        sa.Column("correct", sa.Boolean, nullable=False),
        sa.Column("created_at", UTCDateTime, nullable=False),
        sa.UniqueConstraint("project_id", "worker_id", "item_key", name="uq_practice_answers_worker_item"),
    )


def downgrade() -> None:
    op.drop_table("practice_answers")
