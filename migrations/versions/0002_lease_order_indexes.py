"""indexes for the lease's candidate query (ORDER BY answers_count DESC, id)

Revision ID: 0002
Revises: 0001
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_index("ix_tasks_lease_order", "tasks", ["project_id", "status", sa.text("answers_count DESC"), "id"])
    op.create_index("ix_tasks_lease_order_gold", "tasks",
                    ["project_id", "status", "is_gold", sa.text("answers_count DESC"), "id"])


def downgrade() -> None:
    op.drop_index("ix_tasks_lease_order_gold", table_name="tasks")
    op.drop_index("ix_tasks_lease_order", table_name="tasks")
