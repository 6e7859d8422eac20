""""Fills a slot" and "counts as a vote": each one helper, whose value form and SQL form agree."""
from __future__ import annotations

import itertools

from sqlalchemy import Boolean, Column, Integer, MetaData, String, Table, create_engine, insert, select

from app.statuses import AssignmentStatus, counts_as_vote, fills_a_slot


def test_the_value_and_sql_forms_of_each_word_select_the_same_answers():
    metadata = MetaData()
    rows = Table("rows", metadata, Column("id", Integer, primary_key=True), Column("status", String),
                 Column("blocked", Boolean))
    engine = create_engine("sqlite://")
    metadata.create_all(engine)
    cases = list(itertools.product(list(AssignmentStatus), (False, True)))
    with engine.begin() as conn:
        conn.execute(insert(rows), [{"id": i, "status": s.value, "blocked": b} for i, (s, b) in enumerate(cases)])
        slot = set(conn.scalars(select(rows.c.id).where(fills_a_slot(rows.c.status))))
        vote = set(conn.scalars(select(rows.c.id).where(counts_as_vote(rows.c.status, rows.c.blocked))))
    assert slot == {i for i, (s, _) in enumerate(cases) if fills_a_slot(s.value)}
    assert vote == {i for i, (s, b) in enumerate(cases) if counts_as_vote(s.value, b)}
    # What the words mean: a submitted or approved answer fills its slot; a blocked worker's never votes.
    assert {cases[i][0] for i in slot} == {AssignmentStatus.SUBMITTED, AssignmentStatus.APPROVED}
    assert vote == {i for i in slot if not cases[i][1]}
