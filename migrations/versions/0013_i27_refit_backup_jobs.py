"""coalesced jobs and backups as jobs

Revision ID: 0013_i27_refit_backup_jobs
Revises: 0012_i30_practice

`jobs.rerun`: a coalesced job (one pending refit of a project, one gold check of a worker) asked for
again while it runs is run once more after it, never lost and never doubled. `backups`: a backup
requested through the API or the CLI, written by a job under a temporary name, its manifest last.
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from app.db_types import JSONType, UTCDateTime  # noqa: E402

revision = "0013_i27_refit_backup_jobs"
down_revision = "0012_i30_practice"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("rerun", sa.Boolean, nullable=False, server_default=sa.false()))
    op.create_table(
        "backups",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("status", sa.String(20), nullable=False),
        sa.Column("path", sa.Text),
        sa.Column("manifest", JSONType, nullable=False),
        sa.Column("error", sa.Text),
        sa.Column("created_at", UTCDateTime, nullable=False),
        sa.Column("finished_at", UTCDateTime),
    )


def downgrade() -> None:
    op.drop_table("backups")
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("rerun")
