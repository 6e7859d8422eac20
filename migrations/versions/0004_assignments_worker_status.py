"""the lease a worker holds found by (worker, project, status), not among all their assignments

Revision ID: 0004
Revises: 0003

Every lease first looks for the lease the worker already holds in the project. Through
`ix_assignments_worker (worker_id, project_id)` that read visited every assignment the worker ever
had in the project (on SQLite; PostgreSQL went through all live leases of the project instead), so a
lease got slower with each task a worker did. `ix_assignments_worker_status (worker_id, project_id,
status, leased_at)` replaces it: the read goes straight to the worker's leased rows, in the order it
wants, and every query that used the old index can use this one's first columns.

Not a partial index on `status = 'leased'`: PostgreSQL then also used it for the lease's count of a
task's live leases (a scan of every leased row of the table) in plans made while the table was small.
"""
from __future__ import annotations

from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_index("ix_assignments_worker_status", "assignments", ["worker_id", "project_id", "status", "leased_at"])
    op.drop_index("ix_assignments_worker", table_name="assignments")


def downgrade() -> None:
    op.create_index("ix_assignments_worker", "assignments", ["worker_id", "project_id"])
    op.drop_index("ix_assignments_worker_status", table_name="assignments")
