"""identities of one person linked by an admin

Revision ID: 0011_i26_person_links
Revises: 0010_i34_machine_worker

`workers.person_id` groups the identities an admin linked as one person (a Prolific id and an invitation,
ids the sybil signals group together): the id of the group's lowest-numbered identity, on each of them,
NULL for an identity alone. Indexed: a lease of a linked identity looks up the person's other identities.
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0011_i26_person_links"
down_revision = "0010_i34_machine_worker"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("workers") as batch:
        batch.add_column(sa.Column("person_id", sa.Integer))
    op.create_index("ix_workers_person_id", "workers", ["person_id"])


def downgrade() -> None:
    op.drop_index("ix_workers_person_id", table_name="workers")
    with op.batch_alter_table("workers") as batch:
        batch.drop_column("person_id")
