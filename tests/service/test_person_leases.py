"""Linked identities of one person in the scheduling core (`lease_obstacles`' LINKED): the batch path leaves
them to `lease_in`, which never gives the person two slots of one task, also when two of its identities
lease at the same moment from two transactions (PostgreSQL)."""
from __future__ import annotations

from datetime import datetime, timedelta, timezone

import pytest
import sqlalchemy as sa
from sqlalchemy import insert
from support import insert_project_and_workers, worker_credential

from app.db import make_engine
from app.models import Task
from app.worker_core import leasing
from app.worker_core.leasing import LEASE_ALONE
from app.worker_core.requests import LeaseRequest
from app.worker_core.worker_sql import RetryLater, WorkerTx

NOW = datetime(2026, 6, 1, 12, tzinfo=timezone.utc)


def _seed(conn, n_tasks: int, required: int = 3) -> None:
    """Project 1, workers w0..w7 (ids 1..8) with sessions; w0 and w1 are one person (person 1)."""
    insert_project_and_workers(conn, kind="pairwise_depth", redundancy=required, n_workers=8, created_at=NOW)
    conn.execute(insert(Task), [dict(id=t, project_id=1, external_id=f"t{t}", payload={}, required_answers=required,
                                     answers_count=0, status="open", is_gold=False, created_at=NOW)
                                for t in range(1, n_tasks + 1)])
    conn.execute(sa.text("UPDATE workers SET person_id = 1 WHERE id IN (1, 2)"))


def _lease(tx, w: int):
    return leasing.lease_in(tx, LeaseRequest(1, worker_credential(w), NOW + timedelta(seconds=1)))


def test_linked_identities_lease_different_tasks(database_url):
    engine = make_engine(database_url)
    try:
        with engine.begin() as conn:
            _seed(conn, n_tasks=2)
        with engine.begin() as conn:
            tx = WorkerTx(conn, orm=False)
            first, second, third = _lease(tx, 0), _lease(tx, 1), _lease(tx, 2)
            assert first.task_id == third.task_id == 1  # the lease order's first task, for anyone else
            assert second.task_id == 2
            assert _lease(tx, 2) is not None  # w2 resumes its lease
        with engine.begin() as conn:
            conn.execute(sa.text("UPDATE assignments SET status = 'submitted'"))
        with engine.begin() as conn:
            tx = WorkerTx(conn, orm=False)
            assert _lease(tx, 0) is None and _lease(tx, 1) is None  # both tasks are the person's
    finally:
        engine.dispose()


@pytest.mark.parametrize("database_url", ["postgres"], indirect=True)
@pytest.mark.postgres
def test_the_batch_leaves_linked_identities_to_lease_in(database_url):
    engine = make_engine(database_url)
    try:
        with engine.begin() as conn:
            _seed(conn, n_tasks=4)
        requests = [LeaseRequest(1, worker_credential(w), NOW + timedelta(seconds=1)) for w in (0, 2, 1, 3, 4)]
        with engine.begin() as conn:
            tx = WorkerTx(conn, orm=False)
            got = leasing.lease_many(tx, requests)
            assert [g is LEASE_ALONE for g in got] == [True, False, True, False, False]
            alone = [leasing.lease_in(tx, r) for r, g in zip(requests, got) if g is LEASE_ALONE]
            assert alone[0].task_id != alone[1].task_id
    finally:
        engine.dispose()


@pytest.mark.parametrize("database_url", ["postgres"], indirect=True)
@pytest.mark.postgres
def test_two_identities_of_a_person_leasing_at_once_get_one_slot(database_url):
    """The person's one task with room, leased by w0 in a transaction still open: w1 waits for it (RetryLater),
    and once it commits, finds the task is the person's."""
    engine = make_engine(database_url)
    try:
        with engine.begin() as conn:
            _seed(conn, n_tasks=1)
        first = engine.connect()
        try:
            first.begin()
            assert _lease(WorkerTx(first, orm=False), 0).task_id == 1
            with engine.begin() as conn:
                with pytest.raises(RetryLater):
                    _lease(WorkerTx(conn, orm=False), 1)
            first.commit()
        finally:
            first.close()
        with engine.begin() as conn:
            tx = WorkerTx(conn, orm=False)
            assert _lease(tx, 1) is None
            assert _lease(tx, 2).task_id == 1  # someone else still gets a slot
    finally:
        engine.dispose()
