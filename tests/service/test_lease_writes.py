"""What a lease writes: assignment ids that grow with time, and no index on the submit token's digest."""
from __future__ import annotations

import re
from datetime import datetime, timedelta, timezone

from hypothesis import given
from hypothesis import strategies as st
from support import assignments_indexes_down_and_up, insert_blank_tasks, insert_project_and_workers, worker_credential

from app.db import make_engine
from app.security import SUBMIT_TOKEN_PREFIX, new_assignment_id
from app.worker_core import leasing
from app.worker_core.requests import LeaseRequest
from app.worker_core.worker_sql import WorkerTx

NOW = datetime(2026, 6, 1, tzinfo=timezone.utc)
ID = re.compile(r"[0-9a-f]{32}")

times = st.datetimes(min_value=datetime(2000, 1, 1), max_value=datetime(2400, 1, 1), timezones=st.just(timezone.utc))


@given(times, st.integers(min_value=1, max_value=10**12))
def test_an_assignment_id_sorts_after_every_id_of_an_earlier_millisecond(when, later_ms):
    first, second = new_assignment_id(when), new_assignment_id(when + timedelta(milliseconds=later_ms))
    assert ID.fullmatch(first) and ID.fullmatch(second)
    assert first < second


def test_an_assignment_id_counts_whole_milliseconds_exactly():
    """`timestamp() * 1000` rounded 2243-01-01 00:00:00.001 down into the millisecond before (hypothesis found
    it: the two ids then compared by their random part)."""
    when = datetime(2243, 1, 1, tzinfo=timezone.utc)
    def ms(at: datetime) -> int:
        return int(new_assignment_id(at)[:12], 16)

    for later in (timedelta(milliseconds=1), timedelta(microseconds=1999), timedelta(days=1, milliseconds=1)):
        assert ms(when + later) - ms(when) == later // timedelta(milliseconds=1)
    naive = datetime(2026, 6, 1, 12)  # local time, as `datetime.timestamp` reads it (whole seconds: exact)
    assert ms(naive) == int(naive.timestamp()) * 1000


def test_ids_of_the_same_millisecond_differ():
    ids = {new_assignment_id(NOW) for _ in range(10_000)}
    assert len(ids) == 10_000
    assert {i[:12] for i in ids} == {f"{int(NOW.timestamp() * 1000):012x}"}


def test_leases_get_ids_in_the_order_they_were_taken_and_prefixed_tokens(database_url):
    engine = make_engine(database_url)
    try:
        with engine.begin() as conn:
            insert_project_and_workers(conn, kind="pairwise_depth", redundancy=3, n_workers=30, created_at=NOW)
            insert_blank_tasks(conn, 30, NOW)
        leases = []
        for i in range(30):
            with engine.begin() as conn:
                at = NOW + timedelta(milliseconds=3 * i)
                leases.append(leasing.lease_in(WorkerTx(conn, orm=False), LeaseRequest(1, worker_credential(i), at)))
        ids = [lease.assignment_id for lease in leases]
        assert all(ID.fullmatch(i) for i in ids) and ids == sorted(ids)
        assert all(lease.submit_token.startswith(SUBMIT_TOKEN_PREFIX) for lease in leases)
        with engine.connect() as conn:
            stored = conn.exec_driver_sql("SELECT id FROM assignments ORDER BY id").scalars().all()
        assert stored == ids
    finally:
        engine.dispose()


def test_the_migration_drops_the_submit_token_index_and_back(empty_database_url):
    head, down, again = assignments_indexes_down_and_up(empty_database_url, "0004")
    assert "ix_assignments_submit_token_hash" not in head
    assert down["ix_assignments_submit_token_hash"] == ["submit_token_hash"]
    assert again == head
