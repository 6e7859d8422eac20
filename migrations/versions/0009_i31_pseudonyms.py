"""worker pseudonyms in exports

Revision ID: 0009_i31_pseudonyms
Revises: 0008_i30_task_problems

Exports name workers by a pseudonym (a keyed HMAC of their platform and id, made once per worker and
kept, so it is the same in every export of the deployment) unless the admin asks for raw ids, which the
export then records.
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0009_i31_pseudonyms"
down_revision = "0008_i30_task_problems"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("workers") as batch:
        batch.add_column(sa.Column("pseudonym", sa.String(24)))
    with op.batch_alter_table("exports") as batch:
        batch.add_column(sa.Column("raw_worker_ids", sa.Boolean, nullable=False, server_default=sa.false()))


def downgrade() -> None:
    with op.batch_alter_table("exports") as batch:
        batch.drop_column("raw_worker_ids")
    with op.batch_alter_table("workers") as batch:
        batch.drop_column("pseudonym")
