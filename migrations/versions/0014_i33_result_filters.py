"""what the console's results filters read, as columns

Revision ID: 0014_i33_result_filters
Revises: 0013_i27_refit_backup_jobs

`answers.vote_key` (`annotation_tasks.review.vote_key` of the answer: equal for answers that mean the
same) and `consolidation_results.confidence` (`TaskKind.confidence` of the record), so that the "low
confidence" and "disagree" filters of the results tab filter, sort and page in SQL. Upgrade fills both
for the rows already there, `BATCH` rows at a time; a record of a kind this code does not know keeps a
NULL confidence.
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from annotation_tasks import KINDS
from annotation_tasks.review import vote_key
from app.db_types import JSONType

revision = "0014_i33_result_filters"
down_revision = "0013_i27_refit_backup_jobs"
branch_labels = None
depends_on = None

BATCH = 5_000

# The tables as this migration sees them (not app.models, which follows the head).
_answers = sa.table("answers", sa.column("id", sa.Integer), sa.column("answer", JSONType),
                    sa.column("vote_key", sa.String))
_results = sa.table("consolidation_results", sa.column("consolidation_id", sa.Integer),
                    sa.column("task_id", sa.Integer), sa.column("result", JSONType), sa.column("confidence", sa.Float))
_runs = sa.table("consolidations", sa.column("id", sa.Integer), sa.column("project_id", sa.Integer))
_projects = sa.table("projects", sa.column("id", sa.Integer), sa.column("kind", sa.String))


def _fill_vote_keys(conn) -> None:
    last = 0
    while True:
        rows = conn.execute(sa.select(_answers.c.id, _answers.c.answer).where(_answers.c.id > last)
                            .order_by(_answers.c.id).limit(BATCH)).all()
        if not rows:
            return
        last = rows[-1][0]
        conn.execute(_answers.update().where(_answers.c.id == sa.bindparam("b_id"))
                     .values(vote_key=sa.bindparam("b_key")),
                     [{"b_id": i, "b_key": vote_key(answer)} for i, answer in rows])


def _fill_confidences(conn) -> None:
    runs = conn.execute(sa.select(_runs.c.id, _projects.c.kind).join(_projects, _projects.c.id == _runs.c.project_id)
                        .order_by(_runs.c.id)).all()
    for run_id, kind_name in runs:
        kind = KINDS.get(kind_name)
        if kind is None:
            continue
        last = 0
        while True:
            rows = conn.execute(sa.select(_results.c.task_id, _results.c.result)
                                .where(_results.c.consolidation_id == run_id, _results.c.task_id > last)
                                .order_by(_results.c.task_id).limit(BATCH)).all()
            if not rows:
                break
            last = rows[-1][0]
            conn.execute(_results.update().where(_results.c.consolidation_id == run_id,
                                                 _results.c.task_id == sa.bindparam("b_task"))
                         .values(confidence=sa.bindparam("b_confidence")),
                         [{"b_task": t, "b_confidence": kind.confidence(r)} for t, r in rows])


def upgrade() -> None:
    with op.batch_alter_table("answers") as batch:
        batch.add_column(sa.Column("vote_key", sa.String(16)))
    with op.batch_alter_table("consolidation_results") as batch:
        batch.add_column(sa.Column("confidence", sa.Float))
    conn = op.get_bind()
    _fill_vote_keys(conn)
    _fill_confidences(conn)


def downgrade() -> None:
    with op.batch_alter_table("consolidation_results") as batch:
        batch.drop_column("confidence")
    with op.batch_alter_table("answers") as batch:
        batch.drop_column("vote_key")
