"""PostgreSQL: a batch's leases placed all at once (`leasing.lease_many`) are the leases `lease_in`
one request after the other would give, and never more than a task's free slots."""
from __future__ import annotations

import asyncio
import random
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timedelta, timezone

import pytest
import sqlalchemy as sa
from sqlalchemy import insert
from support import insert_depth_tasks, insert_project_and_workers, insert_sessions, worker_credential

from app.db import make_engine
from app.models import Assignment, Project, Task
from app.security import hash_token
from app.worker_core import leasing
from app.worker_core.group_commit import WorkerDispatcher
from app.worker_core.leasing import LEASE_ALONE, MIN_BATCH
from app.worker_core.requests import AnswerRequest, Lease, LeaseRequest
from app.worker_core.worker_sql import WorkerTx

NOW = datetime(2026, 6, 1, 12, tzinfo=timezone.utc)
N_WORKERS = 12

def _seed(conn, seed: int, n_tasks: int = 10) -> None:
    """Project 1 with tasks of 2 or 3 slots, some answered, some leased: expired leases of any worker,
    active ones of w11 only (it is never among the requests: a worker who holds a lease resumes it)."""
    rng = random.Random(seed)
    insert_project_and_workers(conn, kind="pairwise_depth", redundancy=3, n_workers=N_WORKERS, created_at=NOW)
    tasks, assignments = [], []
    for t in range(1, n_tasks + 1):
        required = rng.choice([2, 3])
        workers = rng.sample(range(1, N_WORKERS + 1), required + 1)
        answered = rng.randint(0, required)
        for w in workers[:answered]:
            assignments.append(dict(status="submitted", task_id=t, worker_id=w, expires_at=NOW))
        if rng.random() < 0.5:  # an expired lease: holds no slot
            assignments.append(dict(status="leased", task_id=t, worker_id=workers[answered],
                                    expires_at=NOW - timedelta(minutes=1)))
        elif answered < required and N_WORKERS not in workers[:answered] and rng.random() < 0.5:
            # an active lease of a worker outside the requests: it takes a slot
            assignments.append(dict(status="leased", task_id=t, worker_id=N_WORKERS,
                                    expires_at=NOW + timedelta(minutes=10)))
        tasks.append(dict(id=t, project_id=1, external_id=f"t{t}", payload={"t": t}, required_answers=required,
                          answers_count=answered, status="complete" if answered == required else "open",
                          is_gold=False, created_at=NOW))
    conn.execute(insert(Task), tasks)
    for i, a in enumerate(assignments):
        conn.execute(insert(Assignment).values(id=f"{i:032x}", project_id=1, submit_token_hash="0" * 64,
                                               session_id=a["worker_id"], leased_at=NOW - timedelta(minutes=20), **a))


def _slots_ok(conn) -> None:
    """The invariant: active leases + counted answers <= required, one assignment per worker and task."""
    over = conn.execute(sa.text(
        "SELECT t.id FROM tasks t WHERE (SELECT count(*) FROM assignments a WHERE a.task_id = t.id AND "
        "(a.status IN ('submitted', 'approved') OR (a.status = 'leased' AND a.expires_at > :now))) "
        "> t.required_answers"), {"now": NOW.replace(tzinfo=None)}).all()
    assert over == []


def _requests(workers) -> list[LeaseRequest]:
    return [LeaseRequest(1, worker_credential(w), NOW + timedelta(seconds=1)) for w in workers]


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.postgres
def test_the_batch_gets_the_tasks_one_lease_after_the_other_would(seed, twin_postgres_engines):
    """Two databases seeded alike: `lease_many` in one, `lease_in` request by request in the other."""
    rng = random.Random(100 + seed)
    workers = rng.sample(range(N_WORKERS - 1), rng.randint(MIN_BATCH, N_WORKERS - 1))  # of w0..w10
    engines = twin_postgres_engines
    for engine in engines:
        with engine.begin() as conn:
            _seed(conn, seed)
    with engines[0].begin() as conn:
        tx = WorkerTx(conn, orm=False)
        batch = leasing.lease_many(tx, _requests(workers))
        placed = [lease for lease in batch if lease is not LEASE_ALONE]
        # Those it leaves alone (no task left among the candidates it read) go to lease_in after it, in
        # their order, as the dispatcher runs them.
        batch = [leasing.lease_in(tx, LeaseRequest(1, worker_credential(w), NOW + timedelta(seconds=1)))
                 if lease is LEASE_ALONE else lease for w, lease in zip(workers, batch)]
        _slots_ok(conn)
    with engines[1].begin() as conn:
        tx = WorkerTx(conn, orm=False)
        one_by_one = [leasing.lease_in(tx, LeaseRequest(1, worker_credential(w), NOW + timedelta(seconds=1)))
                      for w in workers]
    got = [None if lease is None else lease.task_id for lease in batch]
    assert got == [None if lease is None else lease.task_id for lease in one_by_one]
    assert placed
    with engines[0].connect() as conn:
        rows = {r.id: r for r in conn.execute(sa.select(Assignment)).all()}
    for lease in placed:  # stored as `lease_in` stores them: the token's digest, the lease's times
        row = rows[lease.assignment_id]
        assert row.status == "leased" and row.task_id == lease.task_id
        assert row.submit_token_hash == hash_token(lease.submit_token)
        assert row.expires_at == lease.expires_at and row.leased_at == NOW + timedelta(seconds=1)
        assert lease.payload == {"t": lease.task_id} and lease.kind == "pairwise_depth"


@pytest.mark.parametrize("database_url", ["postgres"], indirect=True)
@pytest.mark.postgres
def test_what_the_batch_leaves_to_lease_in(database_url):
    """A credential the service never issued, a blocked worker, one holding a lease, the same worker twice, an
    unknown project, a project with gold, a paused project, a session of another project, no credential, a
    project with a per-worker task cap, a session whose address has its lease cap, a project with a qualification
    threshold: each goes to `lease_in`,
    which has the rule for it (`lease_rule`, the same function)."""
    engine = make_engine(database_url)
    try:
        with engine.begin() as conn:
            _seed(conn, seed=1)
            conn.execute(sa.text("UPDATE workers SET blocked = true WHERE external_id = 'w3'"))
            conn.execute(insert(Project).values(id=2, name="gold", kind="pairwise_depth", redundancy=3,
                                                lease_seconds=900, adaptive=None, instructions="",
                                                config={"gold_rate": 0.2}, status="active", created_at=NOW))
            conn.execute(insert(Project).values(id=3, name="paused", kind="pairwise_depth", redundancy=3,
                                                lease_seconds=900, adaptive=None, instructions="", config={},
                                                status="paused", created_at=NOW))
            conn.execute(insert(Project).values(id=4, name="capped", kind="pairwise_depth", redundancy=3,
                                                lease_seconds=900, adaptive=None, instructions="",
                                                config={"max_tasks_per_worker": 5}, status="active", created_at=NOW))
            insert_sessions(conn, project_id=2, workers=[1], created_at=NOW, first_session_id=100)
            insert_sessions(conn, project_id=3, workers=[2], created_at=NOW, first_session_id=101)
            insert_sessions(conn, project_id=4, workers=[6], created_at=NOW, first_session_id=102)
            conn.execute(insert(Project).values(id=5, name="qualification", kind="pairwise_depth", redundancy=3,
                                                lease_seconds=900, adaptive=None, instructions="",
                                                config={"practice": [{"payload": {"t": 0}, "answer": {"closer": 0}}],
                                                        "qualification_min_correct": 1},
                                                status="active", created_at=NOW))
            insert_sessions(conn, project_id=5, workers=[9], created_at=NOW, first_session_id=103)
            conn.execute(sa.text("UPDATE worker_sessions SET address_lease_cap = 50 WHERE id = 8"))  # w7
        with engine.begin() as conn:
            tx = WorkerTx(conn, orm=False)
            held = leasing.lease_in(tx, LeaseRequest(1, worker_credential(4), NOW))
        later = NOW + timedelta(seconds=1)
        requests = [LeaseRequest(1, worker_credential(0), later), LeaseRequest(1, "0" * 64, later),
                    LeaseRequest(1, worker_credential(3), later), LeaseRequest(1, worker_credential(4), later),
                    LeaseRequest(1, worker_credential(0), later), LeaseRequest(99, worker_credential(1), later),
                    LeaseRequest(2, worker_credential(1, 2), later), LeaseRequest(3, worker_credential(2, 3), later),
                    LeaseRequest(1, "", later), LeaseRequest(1, worker_credential(5), later),
                    LeaseRequest(2, worker_credential(8), later), LeaseRequest(1, None, later),
                    LeaseRequest(4, worker_credential(6, 4), later), LeaseRequest(1, worker_credential(7), later),
                    LeaseRequest(5, worker_credential(9, 5), later)]
        with engine.begin() as conn:
            got = leasing.lease_many(WorkerTx(conn, orm=False), requests)
            placed = [g is not LEASE_ALONE for g in got]
            assert placed == [True, False, False, False, False, False, False, False, False, True,
                              False, False, False, False, False]
            assert held is not None
            _slots_ok(conn)
    finally:
        engine.dispose()


@pytest.mark.parametrize("database_url", ["postgres"], indirect=True)
@pytest.mark.postgres
def test_a_task_another_transaction_holds_is_skipped(database_url):
    """The batch reads the lease order without locks; a task another transaction holds (leasing it too)
    is skipped, and its requests choose again without it: the next unlocked task."""
    engine = make_engine(database_url)
    try:
        with engine.begin() as conn:
            insert_project_and_workers(conn, kind="pairwise_depth", redundancy=3, n_workers=8, created_at=NOW)
            conn.execute(insert(Task), [dict(id=t, project_id=1, external_id=f"t{t}", payload={}, required_answers=1,
                                             answers_count=0, status="open", is_gold=False, created_at=NOW)
                                        for t in range(1, 6)])
        other = engine.connect()
        try:
            other.begin()
            other.execute(sa.text("SELECT id FROM tasks WHERE id = 1 FOR UPDATE"))
            with engine.begin() as conn:
                tx = WorkerTx(conn, orm=False)
                got = leasing.lease_many(tx, _requests([0, 1, 2, 3]))
                # w0 was given task 1, which is locked, and then task 5; the others got tasks 2, 3 and 4.
                assert [lease.task_id for lease in got] == [5, 2, 3, 4]
                _slots_ok(conn)
            with engine.begin() as conn:
                # the only free slot left is on the held task: the requests go to lease_in (which retries)
                assert leasing.lease_many(WorkerTx(conn, orm=False), _requests([4, 5, 6, 7])) == [LEASE_ALONE] * 4
        finally:
            other.rollback()
            other.close()
    finally:
        engine.dispose()


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_sqlite_leases_one_at_a_time(database_url):
    """On SQLite a batch runs alone under the write lock and its statements cost microseconds: nothing to
    gain, so `lease_many` leaves every request to `lease_in`."""
    engine = make_engine(database_url)
    try:
        with engine.begin() as conn:
            _seed(conn, seed=0)
            assert leasing.lease_many(WorkerTx(conn, orm=False), _requests(range(8))) == [LEASE_ALONE] * 8
    finally:
        engine.dispose()


@pytest.mark.parametrize("database_url", ["postgres"], indirect=True)
@pytest.mark.postgres
def test_a_few_leases_are_left_to_lease_in(database_url):
    """Below MIN_BATCH leases `lease_in`'s own query, which stops at the first free task, costs less than
    the batch's fixed statements (measured: docs/performance.md, "PostgreSQL: batch leasing and batch answering")."""
    engine = make_engine(database_url)
    try:
        with engine.begin() as conn:
            _seed(conn, seed=0)
            few = MIN_BATCH - 1
            assert leasing.lease_many(WorkerTx(conn, orm=False), _requests(range(few))) == [LEASE_ALONE] * few
    finally:
        engine.dispose()


@pytest.mark.parametrize("database_url", ["postgres"], indirect=True)
@pytest.mark.postgres
def test_the_dispatcher_batches_leases_and_next_leases(database_url, monkeypatch):
    """Leases and answers that ask for the next task, queued together on one PostgreSQL thread: one
    `lease_many` for all of them, every caller gets their lease, no slot is given twice."""
    engine = make_engine(database_url)
    calls = []
    real = leasing.lease_many
    monkeypatch.setattr(leasing, "lease_many",
                        lambda tx, requests: calls.append(len(requests)) or real(tx, requests))
    try:
        with engine.begin() as conn:
            insert_project_and_workers(conn, kind="pairwise_depth", redundancy=2, n_workers=8, created_at=NOW)
            insert_depth_tasks(conn, n_tasks=8, per_image=2, n_joints=4, answers=0, created_at=NOW)
            conn.execute(sa.text("UPDATE tasks SET status = 'open', required_answers = 2"))
        with engine.begin() as conn:
            tx = WorkerTx(conn, orm=False)
            first = [leasing.lease_in(tx, LeaseRequest(1, worker_credential(w), NOW)) for w in range(4)]
        dispatcher = WorkerDispatcher(engine, threads=1)
        later = NOW + timedelta(seconds=5)
        answer_calls = [AnswerRequest(lease.assignment_id, lease.submit_token, {"closer": 0}, None, 4000, later, 0.0,
                                      (worker_credential(w),), lease_next=True) for w, lease in enumerate(first)]
        lease_calls = [LeaseRequest(1, worker_credential(w), later) for w in range(4, 8)]

        async def gather():
            return await asyncio.gather(*(dispatcher.submit(request) for request in answer_calls + lease_calls))

        with ThreadPoolExecutor(1) as pool:
            results = pool.submit(asyncio.run, gather()).result()
        dispatcher.close()
        assert calls and max(calls) >= 2
        answered = results[:4]
        assert all(r.status == "submitted" and nxt.status == "leased" for r, nxt in answered)
        new_leases = [nxt.lease for _, nxt in answered] + results[4:]
        assert all(isinstance(lease, Lease) for lease in new_leases)
        # Nobody got the task they just answered; every task holds at most its two slots.
        assert all(nxt.lease.task_id != old.task_id for (_, nxt), old in zip(answered, first))
        with engine.connect() as conn:
            _slots_ok(conn)
            leased = conn.execute(sa.text("SELECT count(*) FROM assignments WHERE status = 'leased'")).scalar()
            assert leased == 8
    finally:
        engine.dispose()
