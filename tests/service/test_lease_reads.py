"""The reads every lease makes stay constant-time as a worker's history in a project grows."""
from __future__ import annotations

from datetime import datetime, timedelta, timezone

from sqlalchemy import insert
from support import (
    assignments_indexes_down_and_up,
    insert_blank_tasks,
    insert_project_and_workers,
    insert_votes,
    worker_credential,
)

from app.db import make_engine
from app.models import Assignment
from app.worker_core import leasing, worker_sql
from app.worker_core.requests import LeaseRequest
from app.worker_core.worker_sql import SQL, WorkerTx

NOW = datetime(2026, 6, 1, tzinfo=timezone.utc)
HISTORY = 3_000  # tasks worker 1 has answered in the project


def _seed(conn) -> str:
    """Worker 1 has answered 3,000 tasks of project 1 and holds a lease on task 3,001."""
    insert_project_and_workers(conn, kind="pairwise_depth", redundancy=5, n_workers=3, created_at=NOW)
    insert_blank_tasks(conn, HISTORY + 10, NOW)
    insert_votes(conn, [(v, v + 1, 1) for v in range(HISTORY)], lambda v, t, w: {"closer": 0}, NOW)
    held = "f" * 32
    conn.execute(insert(Assignment).values(
        id=held, project_id=1, task_id=HISTORY + 1, worker_id=1, session_id=1, status="leased",
        submit_token_hash="0" * 64,
        leased_at=NOW, expires_at=NOW + timedelta(minutes=15)))
    return held


def _plan(conn, postgres: bool, name: str, params: dict) -> str:
    sql = worker_sql.DIALECTS[postgres].sql(SQL[name])
    cursor = conn.connection.driver_connection.cursor()
    cursor.execute(("EXPLAIN " if postgres else "EXPLAIN QUERY PLAN ") + sql, params)
    return "\n".join(str(row[-1]) for row in cursor.fetchall())


def test_the_held_lease_read_goes_straight_to_the_workers_leased_rows(database_url):
    """`ix_assignments_worker (worker_id, project_id)` made this read visit all 3,000 past assignments of
    the worker on SQLite (a lease got slower with every task the worker did)."""
    engine = make_engine(database_url)
    try:
        with engine.begin() as conn:
            held = _seed(conn)
        postgres = engine.dialect.name == "postgresql"
        with engine.begin() as conn:
            if postgres:
                conn.exec_driver_sql("ANALYZE assignments")  # what autovacuum does after such a load
            when = worker_sql.DIALECTS[postgres].when(NOW + timedelta(seconds=1))
            name = "project_session_held" if postgres else "held_lease"
            params = {"pid": 1, "wid": 1, "th": worker_credential(0), "now": when}
            plan = _plan(conn, postgres, name, params)
            assert "ix_assignments_worker_status" in plan, plan
            if not postgres:  # the status is part of the search, and no sort of the rows found
                assert "status=?" in plan and "TEMP B-TREE" not in plan, plan
            # and the read finds the lease: what a worker who reloads the page resumes
            tx = WorkerTx(conn, orm=False)
            lease = leasing.lease_in(tx, LeaseRequest(1, worker_credential(0), NOW + timedelta(seconds=1)))
            assert lease is not None and lease.assignment_id == held and lease.task_id == HISTORY + 1
    finally:
        engine.dispose()


def test_the_migration_replaces_the_worker_index_and_back(empty_database_url):
    head, down, again = assignments_indexes_down_and_up(empty_database_url, "0003")
    assert head["ix_assignments_worker_status"] == ["worker_id", "project_id", "status", "leased_at"]
    assert "ix_assignments_worker" not in head
    assert down["ix_assignments_worker"] == ["worker_id", "project_id"]
    assert "ix_assignments_worker_status" not in down
    assert again == head
