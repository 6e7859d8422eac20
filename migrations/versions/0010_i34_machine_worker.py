"""machine votes and each task's risk

Revision ID: 0010_i34_machine_worker
Revises: 0009_i31_pseudonyms

`machine_votes` holds a predictor's answers (uploaded by the admin), each a vote of a worker whose
source is "machine"; `tasks.risk` the online model's last risk of a task, for the "risk_first" lease order.
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from app.db_types import JSONType, UTCDateTime  # noqa: E402

revision = "0010_i34_machine_worker"
down_revision = "0009_i31_pseudonyms"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "machine_votes",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("project_id", sa.Integer, sa.ForeignKey("projects.id"), nullable=False),
        sa.Column("task_id", sa.Integer, sa.ForeignKey("tasks.id"), nullable=False),
        sa.Column("worker_id", sa.Integer, sa.ForeignKey("workers.id"), nullable=False),
        sa.Column("answer", JSONType, nullable=False),
        sa.Column("score", sa.Float),
        sa.Column("created_at", UTCDateTime, nullable=False),
        sa.UniqueConstraint("task_id", "worker_id", name="uq_machine_votes_task_worker"),
    )
    op.create_index("ix_machine_votes_project", "machine_votes", ["project_id", "id"])
    with op.batch_alter_table("tasks") as batch:
        batch.add_column(sa.Column("risk", sa.Float))


def downgrade() -> None:
    with op.batch_alter_table("tasks") as batch:
        batch.drop_column("risk")
    op.drop_index("ix_machine_votes_project", table_name="machine_votes")
    op.drop_table("machine_votes")
