"""per-task consolidation results as rows (consolidation_results), not one JSON blob per run

Revision ID: 0003
Revises: 0002

Upgrade: creates `consolidation_results`, moves every `consolidations.results` blob into it (one run
at a time, in inserts of `BATCH` rows) and drops the column. Downgrade: adds the column back, fills
each run's blob from its rows (keys in task-id order) and drops the table.
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from app.db_types import JSONType

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

BATCH = 5_000

# The tables as this migration sees them (not app.models, which follows the head).
_consolidations = sa.table("consolidations", sa.column("id", sa.Integer), sa.column("results", JSONType))
_results = sa.table("consolidation_results", sa.column("consolidation_id", sa.Integer),
                    sa.column("task_id", sa.Integer), sa.column("result", JSONType),
                    sa.column("overridden", sa.Boolean))


def _run_ids(conn) -> list[int]:
    return list(conn.execute(sa.select(_consolidations.c.id).order_by(_consolidations.c.id)).scalars())


def upgrade() -> None:
    op.create_table(
        "consolidation_results",
        sa.Column("consolidation_id", sa.Integer(), nullable=False),
        sa.Column("task_id", sa.Integer(), nullable=False),
        sa.Column("result", JSONType, nullable=False),
        sa.Column("overridden", sa.Boolean(), nullable=False),
        sa.ForeignKeyConstraint(["consolidation_id"], ["consolidations.id"]),
        sa.ForeignKeyConstraint(["task_id"], ["tasks.id"]),
        sa.PrimaryKeyConstraint("consolidation_id", "task_id"),
        sqlite_with_rowid=False,
    )
    conn = op.get_bind()
    for run_id in _run_ids(conn):
        blob = conn.execute(sa.select(_consolidations.c.results).where(_consolidations.c.id == run_id)).scalar()
        rows = sorted(((int(key), record) for key, record in (blob or {}).items()), key=lambda kv: kv[0])
        del blob
        for start in range(0, len(rows), BATCH):
            conn.execute(_results.insert(), [
                {"consolidation_id": run_id, "task_id": task_id, "result": record,
                 "overridden": isinstance(record, dict) and "override" in record}
                for task_id, record in rows[start:start + BATCH]])
    # SQLite has had ALTER TABLE DROP COLUMN since 3.35 (the column is in no index or constraint);
    # recreating the table instead would trip the foreign keys that point at it.
    with op.batch_alter_table("consolidations", recreate="never") as batch:
        batch.drop_column("results")


def downgrade() -> None:
    # ADD COLUMN ... NOT NULL needs a default for the rows there; each run's blob replaces it below.
    with op.batch_alter_table("consolidations", recreate="never") as batch:
        batch.add_column(sa.Column("results", JSONType, nullable=False, server_default=sa.text("'{}'")))
    conn = op.get_bind()
    for run_id in _run_ids(conn):
        blob: dict = {}
        last = None
        while True:
            stmt = sa.select(_results.c.task_id, _results.c.result).where(_results.c.consolidation_id == run_id)
            if last is not None:
                stmt = stmt.where(_results.c.task_id > last)
            rows = conn.execute(stmt.order_by(_results.c.task_id).limit(BATCH)).all()
            if not rows:
                break
            blob.update((str(task_id), record) for task_id, record in rows)
            last = rows[-1][0]
        conn.execute(_consolidations.update().where(_consolidations.c.id == run_id).values(results=blob))
    if conn.dialect.name != "sqlite":  # as 0001 made it (SQLite would have to recreate the table)
        op.alter_column("consolidations", "results", server_default=None)
    op.drop_table("consolidation_results")
