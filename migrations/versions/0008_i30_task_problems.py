"""task problems: a worker's "report a problem" on a task (an image that did not load, ...)

Revision ID: 0008_i30_task_problems
Revises: 0007_i27_jobs

The report gives the assignment back (its slot opens for another worker); the row tells the admin which
tasks are broken (`GET /api/v1/projects/{id}/problems`).
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from app.db_types import UTCDateTime  # noqa: E402

revision = "0008_i30_task_problems"
down_revision = "0007_i27_jobs"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "task_problems",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("project_id", sa.Integer, sa.ForeignKey("projects.id"), nullable=False),
        sa.Column("task_id", sa.Integer, sa.ForeignKey("tasks.id"), nullable=False),
        sa.Column("worker_id", sa.Integer, sa.ForeignKey("workers.id"), nullable=False),
        sa.Column("assignment_id", sa.String(32), nullable=False),
        sa.Column("problem", sa.String(40), nullable=False),
        sa.Column("detail", sa.Text),
        sa.Column("created_at", UTCDateTime, nullable=False),
    )
    op.create_index("ix_task_problems_project", "task_problems", ["project_id", "id"])


def downgrade() -> None:
    op.drop_index("ix_task_problems_project", table_name="task_problems")
    op.drop_table("task_problems")
