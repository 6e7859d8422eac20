"""PostgreSQL: a batch's answers stored all at once (`answering.answer_many`, and `answer_in` for what it
leaves alone) end as `answer_in` one answer after the other ends: the same replies, the same rows."""
from __future__ import annotations

import asyncio
import collections
import random
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timedelta, timezone

import pytest
import sqlalchemy as sa
from sqlalchemy import insert
from support import insert_project_and_workers, worker_credential

from app.db import make_engine
from app.models import Assignment, Task
from app.security import hash_token
from app.services.errors import ServiceError
from app.worker_core import answering
from app.worker_core.answering import ANSWER_ALONE, MIN_BATCH
from app.worker_core.group_commit import WorkerDispatcher
from app.worker_core.requests import AnswerRequest
from app.worker_core.worker_sql import WorkerTx

NOW = datetime(2026, 6, 1, 12, tzinfo=timezone.utc)
N_WORKERS = 12
MIN_SECONDS = 2.0  # answers faster than this flag their worker
PAYLOAD = {"image": {"url": "images/im0.jpg", "width": 300, "height": 300}, "keypoints": [[1.0, 2.0], [30.0, 40.0]],
           "keypoint_names": ["j0", "j1"], "pair": [0, 1], "visibility": [2, 2]}


def _seed(conn, seed: int, n_tasks: int = 8) -> list[tuple[str, int, int]]:
    """Project 1, tasks of 2 or 3 slots (some answered already), and a lease of each free slot: live ones,
    a few expired. Returns the leases as (assignment id, task, worker); a lease's token is `tok-<id>`."""
    rng = random.Random(seed)
    insert_project_and_workers(conn, kind="pairwise_depth", redundancy=3, n_workers=N_WORKERS, created_at=NOW)
    conn.execute(sa.text("UPDATE workers SET flagged = true WHERE id = 2"))
    conn.execute(sa.text("UPDATE workers SET blocked = true WHERE id = 3"))
    tasks, leases = [], []
    for t in range(1, n_tasks + 1):
        required = rng.choice([2, 3])
        answered = rng.randint(0, required - 1)
        tasks.append(dict(id=t, project_id=1, external_id=f"t{t}", payload=PAYLOAD,
                          required_answers=required, answers_count=answered, status="open", is_gold=False,
                          created_at=NOW))
        for w in rng.sample(range(1, N_WORKERS + 1), required - answered):
            leases.append((f"{len(leases):032x}", t, w))
    conn.execute(insert(Task), tasks)
    for aid, t, w in leases:
        expired = rng.random() < 0.15
        conn.execute(insert(Assignment).values(
            id=aid, project_id=1, task_id=t, worker_id=w, session_id=w, status="leased",
            submit_token_hash=hash_token(f"tok-{aid}"),
            leased_at=NOW - timedelta(minutes=20), expires_at=NOW + timedelta(minutes=-1 if expired else 10)))
    return leases


def _requests(leases, seed: int) -> list[AnswerRequest]:
    """Every lease answered, in a shuffled order, with a sprinkling of what a crowd also sends: a wrong
    token, an invalid answer, an answer too fast, the same answer sent twice, an unknown assignment, another
    worker's session with the right submit token, no worker credential at all."""
    rng = random.Random(1000 + seed)
    later = NOW + timedelta(seconds=30)
    requests = []
    for aid, _, w in rng.sample(leases, len(leases)):
        token, answer, active_ms = f"tok-{aid}", {"closer": rng.randint(0, 1)}, 5000
        credential = (worker_credential(w - 1),)
        roll = rng.random()
        if roll < 0.08:
            token = "tok-wrong"
        elif roll < 0.16:
            answer = {"closer": 7}
        elif roll < 0.26:
            active_ms = 300
        elif roll < 0.29:
            credential = (worker_credential(w % N_WORKERS),)  # another worker's session
        elif roll < 0.31:
            credential = ()
        requests.append(AnswerRequest(aid, token, answer, f"c-{aid}", active_ms, later, MIN_SECONDS, credential))
        if rng.random() < 0.1:
            requests.append(requests[-1])  # a resend: stored once, the second reply says duplicate
    requests.insert(rng.randrange(len(requests)), AnswerRequest("f" * 32, "tok", {"closer": 0}, None, 5000, later,
                                                                MIN_SECONDS, (worker_credential(0),)))
    return requests


def _answer_alone(tx, request: AnswerRequest):
    try:
        return answering.answer_in(tx, request)
    except ServiceError as exc:  # the dispatcher's reply: the error, with what was written before it kept
        return (type(exc).__name__, str(exc))


def _state(conn) -> dict:
    q = lambda text: sorted(tuple(row) for row in conn.execute(sa.text(text)).all())  # noqa: E731
    return {
        "answers": q("SELECT assignment_id, project_id, task_id, worker_id, CAST(answer AS TEXT), "
                     "client_submission_id, started_at, submitted_at, active_ms, flagged_fast, vote_key FROM answers"),
        "assignments": q("SELECT id, status, submitted_at FROM assignments"),
        "tasks": q("SELECT id, answers_count, required_answers, status FROM tasks"),
        "workers": q("SELECT id, flagged, flag_reason, blocked FROM workers"),
    }


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.postgres
def test_the_batch_ends_as_answer_in_one_after_the_other(seed, twin_postgres_engines):
    """Two databases seeded alike: `answer_many` (then `answer_in` for what it left) in one, `answer_in`
    answer by answer in the other. Same reply to every request, same rows, and each task's count is its
    answers."""
    engines = twin_postgres_engines
    for engine in engines:
        with engine.begin() as conn:
            leases = _seed(conn, seed)
    requests = _requests(leases, seed)
    with engines[0].connect() as conn:
        seeded = dict(conn.execute(sa.text("SELECT id, answers_count FROM tasks")).all())
    with engines[0].begin() as conn:
        tx = WorkerTx(conn, orm=False)
        stored = answering.answer_many(tx, requests)
        batch = [_answer_alone(tx, r) if s is ANSWER_ALONE else s for r, s in zip(requests, stored)]
    with engines[1].begin() as conn:
        tx = WorkerTx(conn, orm=False)
        one_by_one = [_answer_alone(tx, r) for r in requests]
    assert batch == one_by_one
    # Most of the batch was stored by the two statements, and a task often had several answers in it.
    in_bulk = [requests[i] for i, s in enumerate(stored) if s is not ANSWER_ALONE]
    assert len(in_bulk) >= len(requests) // 3
    tasks_in_bulk = [dict((aid, t) for aid, t, _ in leases)[r.assignment_id] for r in in_bulk]
    assert len(set(tasks_in_bulk)) < len(tasks_in_bulk)
    with engines[0].connect() as conn0, engines[1].connect() as conn1:
        state = _state(conn0)
        assert state == _state(conn1)
        answers_per_task = dict(conn0.execute(sa.text(
            "SELECT task_id, count(*) FROM answers GROUP BY task_id")).all())
    for task_id, count, required, status in state["tasks"]:
        assert count == seeded[task_id] + answers_per_task.get(task_id, 0) <= required
        assert status == ("complete" if count == required else "open")


@pytest.mark.parametrize("database_url", ["postgres"], indirect=True)
@pytest.mark.postgres
def test_what_the_batch_leaves_to_answer_in(database_url):
    """Each case with a rule of its own goes to `answer_in`: a wrong token, an expired lease, a blocked
    worker, an invalid answer, a newly too-fast worker, a gold task, an answer that completes its task under
    adaptive redundancy, an unknown or over-long id, a resend, and an assignment another transaction holds."""
    engine = make_engine(database_url)
    try:
        with engine.begin() as conn:
            insert_project_and_workers(conn, kind="pairwise_depth", redundancy=3, n_workers=N_WORKERS,
                                       created_at=NOW)
            conn.execute(sa.text("UPDATE workers SET blocked = true WHERE id = 3"))
            conn.execute(sa.text("UPDATE projects SET adaptive = CAST(:a AS JSONB)"),
                         {"a": '{"min_risk": 0.05, "max_answers": 5}'})
            conn.execute(insert(Task), [dict(id=t, project_id=1, external_id=f"t{t}", payload=PAYLOAD,
                                             required_answers=3, answers_count=2 if t == 9 else 0, status="open",
                                             is_gold=t == 8, created_at=NOW) for t in range(1, 13)])
            for t in range(1, 13):  # lease a{t}: task t, worker t
                conn.execute(insert(Assignment).values(
                    id=f"a{t}", project_id=1, task_id=t, worker_id=t, session_id=t, status="leased",
                    submit_token_hash=hash_token(f"tok{t}"), leased_at=NOW - timedelta(minutes=5),
                    expires_at=NOW + timedelta(minutes=-1 if t == 2 else 10)))
        later = NOW + timedelta(seconds=30)

        def request(t, token=None, answer=None, active_ms=5000, aid=None, credential=None):
            return AnswerRequest(aid or f"a{t}", token or f"tok{t}", answer or {"closer": 1}, None, active_ms, later,
                                 MIN_SECONDS, credential if credential is not None else (worker_credential(t - 1),))

        requests = [request(1), request(4, token="tok1"), request(2), request(3), request(5, answer={"closer": 3}),
                    request(6, active_ms=100), request(8), request(9), request(0, aid="nope"),
                    request(0, aid="x" * 65), request(7), request(7), request(10), request(11), request(12),
                    request(4, credential=(worker_credential(0),)), request(4, credential=())]
        other = engine.connect()
        try:
            other.begin()
            other.execute(sa.text("SELECT id FROM tasks WHERE id = 12 FOR UPDATE"))
            with engine.begin() as conn:
                got = answering.answer_many(WorkerTx(conn, orm=False), requests)
        finally:
            other.rollback()
            other.close()
        assert [g is not ANSWER_ALONE for g in got] == [
            True, False, False, False, False, False, False, False, False, False, True, False, True, True, False,
            False, False]
        assert all(g.status == "submitted" and not g.task_complete for g in got if g is not ANSWER_ALONE)
        with engine.connect() as conn:
            stored = dict(conn.execute(sa.text("SELECT assignment_id, task_id FROM answers")).all())
            assert stored == {"a1": 1, "a7": 7, "a10": 10, "a11": 11}
            counts = dict(conn.execute(sa.text("SELECT id, answers_count FROM tasks")).all())
            assert counts == {t: 1 if t in (1, 7, 10, 11) else 2 if t == 9 else 0 for t in range(1, 13)}
    finally:
        engine.dispose()


def test_sqlite_and_a_few_answers_go_one_at_a_time(database_url):
    """On SQLite a batch runs alone under the write lock and its statements cost microseconds; on
    PostgreSQL, below MIN_BATCH answers the two statements of `answer_in` are as cheap. Nothing is stored."""
    engine = make_engine(database_url)
    try:
        with engine.begin() as conn:
            leases = _seed(conn, seed=0)
        requests = [AnswerRequest(aid, f"tok-{aid}", {"closer": 0}, None, 5000, NOW, 0.0, (worker_credential(w - 1),))
                    for aid, _, w in leases]
        few = requests if engine.dialect.name == "sqlite" else requests[: MIN_BATCH - 1]
        with engine.begin() as conn:
            assert answering.answer_many(WorkerTx(conn, orm=False), few) == [ANSWER_ALONE] * len(few)
            assert conn.execute(sa.text("SELECT count(*) FROM answers")).scalar() == 0
    finally:
        engine.dispose()


@pytest.mark.parametrize("database_url", ["postgres"], indirect=True)
@pytest.mark.postgres
def test_the_dispatcher_stores_a_batch_of_answers_at_once(database_url, monkeypatch):
    """Answers of the same tasks, some asking for the next task, queued together on one PostgreSQL thread:
    one `answer_many` for them, every caller gets their reply, the task filled by the last answer is
    complete, and the next leases go elsewhere."""
    engine = make_engine(database_url)
    calls = []
    real = answering.answer_many
    monkeypatch.setattr(answering, "answer_many",
                        lambda tx, requests: calls.append(len(requests)) or real(tx, requests))
    try:
        with engine.begin() as conn:
            leases = _seed(conn, seed=3)
            conn.execute(sa.text("UPDATE workers SET flagged = false, blocked = false"))
            conn.execute(sa.text("UPDATE assignments SET expires_at = :e"), {"e": NOW + timedelta(minutes=10)})
        dispatcher = WorkerDispatcher(engine, threads=1)
        later = NOW + timedelta(seconds=5)
        # Only a worker who holds no other lease asks for the next task: one who does would resume that lease
        # under a new token, and their own answer to it, in flight with the old token, would be refused.
        holds = collections.Counter(w for *_, w in leases)
        asks = [i % 2 == 1 and holds[w] == 1 for i, (*_, w) in enumerate(leases)]
        requests = [AnswerRequest(aid, f"tok-{aid}", {"closer": 1}, f"c-{aid}", 4000, later, 0.0,
                                  (worker_credential(w - 1),), lease_next=ask)
                    for ask, (aid, _, w) in zip(asks, leases)]

        async def gather():
            return await asyncio.gather(*(dispatcher.submit(request) for request in requests))

        with ThreadPoolExecutor(1) as pool:
            results = pool.submit(asyncio.run, gather()).result()
        dispatcher.close()
        assert calls and max(calls) >= MIN_BATCH
        assert any(asks)
        replies = [r[0] if ask else r for ask, r in zip(asks, results)]
        assert all(r.status == "submitted" and not r.duplicate for r in replies)
        task_of = {aid: t for aid, t, _ in leases}
        for i, (_, task_id, _) in enumerate(leases):
            if asks[i]:  # the next lease is of another task, or there is none left for that worker
                following = results[i][1]
                assert following.status in ("leased", "nothing_left")
                assert following.lease is None or following.lease.task_id != task_id
        with engine.connect() as conn:
            rows = conn.execute(sa.text("SELECT id, answers_count, required_answers, status FROM tasks")).all()
            assert all(count == required and status == "complete" for _, count, required, status in rows)
            # Each task's last answer (in the order the batch stored them) is the one that says complete.
            complete = {task_of[request.assignment_id] for request, r in zip(requests, replies) if r.task_complete}
            assert complete == {task_id for task_id, *_ in rows}
    finally:
        engine.dispose()


@pytest.mark.parametrize("database_url", ["postgres"], indirect=True)
@pytest.mark.postgres
def test_the_batch_statements_are_never_run_from_a_prepared_plan(database_url):
    """psycopg prepares a statement on its fifth run and PostgreSQL keeps the plan: made while a young
    database's `assignments` was small, the batch's read of its answer contexts kept a sequential scan that
    grew with every lease. The batch statements are planned at each run; the single-row ones stay prepared."""
    engine = make_engine(database_url)
    try:
        with engine.begin() as conn:
            leases = _seed(conn, seed=2)
        requests = [AnswerRequest(aid, "tok-wrong", {"closer": 0}, None, 5000, NOW, 0.0, (worker_credential(w - 1),))
                    for aid, _, w in leases]
        with engine.begin() as conn:
            tx = WorkerTx(conn, orm=False)
            for _ in range(8):
                answering.answer_many(tx, requests)  # nothing stored (wrong tokens): the read alone
                tx.first("answer_context", {"aid": leases[0][0]})
            prepared = [text for (text,) in conn.execute(sa.text("SELECT statement FROM pg_prepared_statements"))]
        assert any("WHERE a.id = $1" in text for text in prepared)
        assert not any("ANY(CAST($1 AS TEXT[]))" in text for text in prepared)
    finally:
        engine.dispose()
