"""Group commit of the worker routes (app/worker_core/group_commit.py): many requests per transaction, none
lost to another's failure, and the fast path answering exactly as the FastAPI routes do."""
from __future__ import annotations

import asyncio
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor

import pytest
import sqlalchemy as sa
from sqlalchemy import select
from support import answer, lease, make_project, open_worker_session

from app.db import make_engine
from app.migrate import upgrade_to_head
from app.models import Answer
from app.routers import assignments
from app.services.errors import Conflict
from app.worker_core.group_commit import WorkerDispatcher
from app.worker_core.worker_sql import RetryLater


@pytest.fixture
def notes_engine(database_url):
    engine = make_engine(database_url)
    with engine.begin() as conn:
        conn.exec_driver_sql("CREATE TABLE notes (id INTEGER PRIMARY KEY, text VARCHAR(20) NOT NULL)")
    yield engine
    engine.dispose()


def _insert(tx, note_id: int, text: str | None):
    tx.connection.execute(sa.text("INSERT INTO notes (id, text) VALUES (:id, :text)"), {"id": note_id, "text": text})
    return note_id


def _insert_then_conflict(tx, note_id: int):
    _insert(tx, note_id, "kept")
    raise Conflict("refused, but what was written stays")


def _insert_then_crash(tx, note_id: int):
    _insert(tx, note_id, "lost")
    raise RuntimeError("a bug in one operation")


def _gather(dispatcher, calls):
    """The calls at once from one event loop (in a thread of its own: the session's browser tests leave
    Playwright's loop running in this one)."""
    async def gather():
        return await asyncio.gather(*(dispatcher.call(op, *args) for op, *args in calls), return_exceptions=True)

    with ThreadPoolExecutor(1) as pool:
        return pool.submit(asyncio.run, gather()).result()


def _notes(engine) -> dict[int, str]:
    with engine.connect() as conn:
        return dict(conn.execute(sa.text("SELECT id, text FROM notes")).all())


def _check_failure_rules(dispatcher, engine) -> None:
    """33 calls in one batch: a bug, a 409 after writing and a database error among 30 good writes."""
    calls = [(_insert, i, f"n{i}") for i in range(30)]
    calls.insert(10, (_insert_then_crash, 100))
    calls.insert(20, (_insert_then_conflict, 200))
    calls.insert(25, (_insert, 300, None))  # NOT NULL violated: a database error
    results = _gather(dispatcher, calls)
    dispatcher.close()

    assert isinstance(results[10], RuntimeError) and "a bug in one operation" in str(results[10])
    assert isinstance(results[20], Conflict) and results[20].detail == "refused, but what was written stays"
    assert isinstance(results[25], sa.exc.IntegrityError)
    assert [r for r in results if isinstance(r, int)] == list(range(30))
    assert _notes(engine) == {**{i: f"n{i}" for i in range(30)}, 200: "kept"}


@pytest.mark.parametrize("on_loop", [True, False], ids=["on the loop", "on a thread"])
def test_one_failing_operation_loses_nothing_of_the_others(notes_engine, on_loop):
    _check_failure_rules(WorkerDispatcher(notes_engine, max_batch=64, on_loop=on_loop), notes_engine)


@pytest.mark.parametrize("threads", [1, 4])
def test_concurrent_calls_share_transactions(notes_engine, threads):
    dispatcher = WorkerDispatcher(notes_engine, max_batch=16, threads=threads)
    results = _gather(dispatcher, [(_insert, i, "x") for i in range(200)])
    dispatcher.close()
    assert results == list(range(200))
    assert len(_notes(notes_engine)) == 200
    assert dispatcher.calls == 200
    if threads == 1:
        assert dispatcher.batches <= 200 // 16 + 2  # 16 to a commit (the first may go alone), not 1
    else:
        assert dispatcher.batches < 200 // 2


def test_retry_later_runs_again_after_the_batch_commits(notes_engine):
    attempts = Counter()

    def busy_twice(tx, note_id):
        attempts[note_id] += 1
        if attempts[note_id] <= 2:
            raise RetryLater()
        return _insert(tx, note_id, "third time")

    dispatcher = WorkerDispatcher(notes_engine)
    assert _gather(dispatcher, [(busy_twice, 1), (_insert, 2, "y")]) == [1, 2]
    dispatcher.close()
    assert attempts[1] == 3 and _notes(notes_engine) == {1: "third time", 2: "y"}


@pytest.fixture
def sqlite_notes(tmp_path):
    url = f"sqlite:///{tmp_path / 'notes.db'}"
    engine = make_engine(url)
    with engine.begin() as conn:
        conn.exec_driver_sql("CREATE TABLE notes (id INTEGER PRIMARY KEY, text VARCHAR(20) NOT NULL)")
    yield engine, url
    engine.dispose()


def _needs_orm(tx, note_id: int):
    tx.session()  # what adaptive redundancy, gold checks and a build's next stage do
    return _insert(tx, note_id, "orm")


def test_sqlite_batches_run_on_the_event_loop_and_orm_work_goes_to_a_thread(sqlite_notes):
    engine, _ = sqlite_notes
    dispatcher = WorkerDispatcher(engine)
    assert _gather(dispatcher, [(_insert, i, "x") for i in range(20)]) == list(range(20))
    assert (dispatcher.loop_batches, dispatcher.handed_off, dispatcher.running) == (1, 0, 0)  # no thread at all

    # One operation needs the ORM: its batch is rolled back and runs again, whole, on a thread.
    calls = [(_insert, i, "y") for i in range(20, 30)] + [(_needs_orm, 100)] + [(_insert, 30, "y")]
    assert _gather(dispatcher, calls) == list(range(20, 30)) + [100, 30]
    dispatcher.close()
    assert dispatcher.handed_off == 1 and dispatcher.loop_batches == 1
    assert _notes(engine) == {**{i: "x" for i in range(20)}, **{i: "y" for i in range(20, 31)}, 100: "orm"}


@pytest.mark.parametrize("poll_limit, on_loop", [(5.0, True), (0.02, False)],
                         ids=["lock freed soon: the loop takes it", "lock busy too long: a thread waits for it"])
def test_a_busy_write_lock_never_blocks_the_event_loop(sqlite_notes, poll_limit, on_loop):
    engine, url = sqlite_notes
    other = make_engine(url)  # another process's engine: its own thread lock, the same file lock
    dispatcher = WorkerDispatcher(engine, lock_poll_limit=poll_limit)
    held, release = threading.Event(), threading.Event()

    def hold_the_write_lock():
        with other.begin() as conn:
            conn.exec_driver_sql("INSERT INTO notes (id, text) VALUES (900, 'other')")
            held.set()
            release.wait(10)

    async def scenario():
        loop = asyncio.get_running_loop()
        holder = loop.run_in_executor(None, hold_the_write_lock)
        await loop.run_in_executor(None, held.wait)
        call = asyncio.ensure_future(dispatcher.call(_insert, 1, "mine"))
        started = time.monotonic()
        for _ in range(10):
            await asyncio.sleep(0.01)  # a loop blocked on the lock would not get here before `release`
        ticking = time.monotonic() - started
        waiting = not call.done()
        release.set()
        await holder
        return ticking, waiting, await call

    with ThreadPoolExecutor(1) as pool:
        ticking, waiting, result = pool.submit(asyncio.run, scenario()).result()
    dispatcher.close()
    other.dispose()
    assert ticking < 5 and waiting and result == 1
    assert (dispatcher.loop_batches, dispatcher.handed_off) == ((1, 0) if on_loop else (0, 1))
    assert _notes(engine) == {900: "other", 1: "mine"}


def test_the_thread_stops_when_idle_and_starts_again(notes_engine):
    dispatcher = WorkerDispatcher(notes_engine, idle_seconds=0.05)
    assert _gather(dispatcher, [(_insert, 1, "a")]) == [1]
    dispatcher.close()
    assert dispatcher.running == 0
    assert _gather(dispatcher, [(_insert, 2, "b")]) == [2]
    dispatcher.close()
    assert _notes(notes_engine) == {1: "a", 2: "b"}


def test_pages_and_api_lease_together_without_over_assigning(service):
    """The session path (annotator pages, scripts) and the group-committed API path on one project."""
    from app.worker_core import answering, leasing

    pid = make_project(service, n_tasks=30, redundancy=3)

    def by_api(w: int) -> int:
        done = 0
        while (r := lease(service, pid, f"api{w}")).status_code == 201:
            assert answer(service, r.json(), csid=r.json()["assignment_id"]).status_code == 200
            done += 1
        assert r.status_code == 204, r.text
        return done

    def by_session(w: int) -> int:
        done = 0
        with service.app.state.sessionmaker() as session:
            credential = open_worker_session(session, pid, f"page{w}", service.clock())
        while True:
            with service.app.state.sessionmaker() as session:
                got = leasing.lease_next(session, pid, credential, service.clock())
            if got is None:
                return done
            with service.app.state.sessionmaker() as session:
                answering.submit_answer(session, got.assignment_id, got.submit_token, {"closer": 0}, None, None,
                                         service.clock(), 0.0, credential)
            done += 1

    with ThreadPoolExecutor(12) as pool:
        totals = list(pool.map(lambda w: (by_api if w % 2 else by_session)(w), range(12)))
    assert sum(totals) == 90
    with service.app.state.sessionmaker() as session:
        pairs = session.execute(select(Answer.task_id, Answer.worker_id)).all()
    assert len(pairs) == len(set(pairs)) == 90
    assert set(Counter(t for t, _ in pairs).values()) == {3}


def _exchange(svc, pid: int) -> list[tuple[int, object]]:
    """The same requests, good and bad, in order: (status, body) of each."""
    out = []

    def post(path, **kw):
        r = svc.anon.post(path, **kw)
        out.append((r.status_code, r.json() if r.content else None))
        return r

    first = post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": "same"}).json()
    post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": ""})
    post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": "w", "extra": 1})
    post(f"/api/v1/projects/{pid}/assignments", content=b"[", headers={"content-type": "application/json"})
    post("/api/v1/projects/999999/assignments", json={"worker_id": "w"})
    aid = first["assignment_id"]
    post(f"/api/v1/assignments/{aid}/answer", json={"submit_token": "wrong", "answer": {"closer": 1}})
    post(f"/api/v1/assignments/{aid}/answer", json={"submit_token": first["submit_token"], "answer": {"closer": 7}})
    post(f"/api/v1/assignments/{aid}/answer", json={"submit_token": first["submit_token"], "answer": {"closer": 1},
                                                    "client_submission_id": "c1"})
    post(f"/api/v1/assignments/{aid}/answer", json={"submit_token": first["submit_token"], "answer": {"closer": 1},
                                                    "client_submission_id": "c1"})
    post(f"/api/v1/assignments/{aid}/answer", json={"submit_token": first["submit_token"], "answer": {"closer": 0}})
    post("/api/v1/assignments/nope/answer", json={"submit_token": "t", "answer": {}})  # no credential: 401
    post("/api/v1/assignments/nope/answer", json={"submit_token": "t", "answer": {}},
         headers={"Authorization": f"Bearer {svc.anon.jar.token_for(pid, 'same')}"})
    for _ in range(3):
        post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": "same"})
    other = post(f"/api/v1/projects/{pid}/assignments", json={"worker_id": "other"}).json()
    post(f"/api/v1/assignments/{other['assignment_id']}/answer",
         json={"submit_token": other["submit_token"], "answer": {"closer": 0}, "lease_next": True})
    return out


def _scrub(exchange):
    """Tokens, ids, receipts and times differ run to run; statuses and messages must not."""
    def clean(body):
        if isinstance(body, dict):
            return {k: clean(v) for k, v in body.items()
                    if k not in ("assignment_id", "submit_token", "expires_at", "receipt", "worker_token")}
        if isinstance(body, list):
            return [clean(v) for v in body]
        return body
    return [(status, clean(body)) for status, body in exchange]


def _run_exchange(tmp_path, name: str):
    from conftest import _service

    (tmp_path / name).mkdir()
    url = f"sqlite:///{tmp_path / name / 'crowdset.db'}"
    upgrade_to_head(url)
    gen = _service(url, tmp_path / name)
    svc = next(gen)
    try:
        return _exchange(svc, make_project(svc, n_tasks=3, redundancy=1))
    finally:
        gen.close()


def test_fast_path_answers_exactly_as_the_fastapi_routes(tmp_path, monkeypatch):
    fast_exchange = _run_exchange(tmp_path, "fast")
    monkeypatch.setattr(assignments, "FAST_ROUTES", ())  # every request through FastAPI's routing
    routed_exchange = _run_exchange(tmp_path, "routed")

    assert [s for s, _ in fast_exchange] == [201, 422, 422, 422, 404, 403, 422, 200, 200, 409, 401, 404, 201, 201, 201,
                                             201, 200]
    assert _scrub(fast_exchange) == _scrub(routed_exchange)
    assert fast_exchange[-1][1]["next_status"] == "nothing_left" and fast_exchange[-1][1]["next"] is None


# ---------------------------------------------------------------- PostgreSQL: the database process -----
@pytest.fixture
def pg_notes():
    from conftest import drop_postgres_database, new_postgres_database

    url = new_postgres_database()
    engine = make_engine(url)
    with engine.begin() as conn:
        conn.exec_driver_sql("CREATE TABLE notes (id INTEGER PRIMARY KEY, text VARCHAR(20) NOT NULL)")
    yield engine
    engine.dispose()
    drop_postgres_database(url)


def _sleep_then_insert(tx, note_id: int, seconds: float):
    time.sleep(seconds)
    return _insert(tx, note_id, "slept")


@pytest.mark.slow  # starts a database process: ~3 s of CPU
@pytest.mark.postgres
def test_a_database_process_keeps_the_failure_rules(pg_notes):
    dispatcher = WorkerDispatcher(pg_notes, max_batch=64, process=True)
    dispatcher.start()
    child = dispatcher._process._child
    _check_failure_rules(dispatcher, pg_notes)
    assert not child.is_alive() and child.exitcode == 0  # close() let it finish and stop


@pytest.mark.slow  # starts database processes: ~3 s of CPU
@pytest.mark.postgres
def test_a_dead_database_process_fails_its_calls_with_503_and_the_next_call_starts_another(pg_notes):
    import os
    import signal

    from app.services.errors import Unavailable

    dispatcher = WorkerDispatcher(pg_notes, process=True)

    async def scenario():
        pending = asyncio.ensure_future(dispatcher.call(_sleep_then_insert, 1, 30.0))
        await asyncio.sleep(0.2)
        os.kill(dispatcher._process._child.pid, signal.SIGKILL)
        try:
            await asyncio.wait_for(pending, 20)
        except Unavailable as exc:
            first = exc
        return first, await dispatcher.call(_insert, 2, "after")

    with ThreadPoolExecutor(1) as pool:
        failed, after = pool.submit(asyncio.run, scenario()).result()
    dispatcher.close()
    assert failed.status_code == 503 and "try again" in failed.detail
    assert after == 2
    assert _notes(pg_notes) == {2: "after"}  # the killed batch never committed


@pytest.mark.postgres
def test_a_kept_connection_that_died_costs_no_call(pg_notes):
    """The PostgreSQL thread keeps its connection between batches (no pool ping); when the server ends it,
    the next batch runs again on a fresh connection instead of failing."""
    from conftest import _pg_admin_engine, postgres_base_url

    dispatcher = WorkerDispatcher(pg_notes)
    assert _gather(dispatcher, [(_insert, 1, "a")]) == [1]
    admin = _pg_admin_engine(postgres_base_url())
    with admin.connect() as conn:
        ended = conn.execute(sa.text("SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                                     "WHERE datname = :db AND pid <> pg_backend_pid()"),
                             {"db": pg_notes.url.database}).scalars().all()
    admin.dispose()
    assert ended and all(ended)
    assert _gather(dispatcher, [(_insert, 2, "b")]) == [2]
    assert _gather(dispatcher, [(_insert, i, "c") for i in range(3, 10)]) == list(range(3, 10))
    dispatcher.close()
    assert len(_notes(pg_notes)) == 9


def test_service_errors_cross_a_process_with_their_detail():
    import pickle

    from app.services.errors import Invalid, Unavailable
    from app.worker_core.calls import Call, dump_results

    detail = [{"loc": ["answer", "closer"], "msg": "must be 0 or 1"}]
    again = pickle.loads(pickle.dumps(Invalid(detail)))
    assert type(again) is Invalid and again.detail == detail and again.status_code == 422
    assert pickle.loads(pickle.dumps(Unavailable("x"))).status_code == 503

    class Local(Exception):  # defined in a function: pickle cannot find it by name
        pass

    items = [Call(_insert, (), None, None, key=key) for key in (7, 8, 9)]
    items[0].outcome, items[0].failed = 3, False
    items[1].outcome, items[1].failed = Local("driver state"), True
    items[2].outcome, items[2].failed = Local("a result"), False  # a result that cannot go back is a failure
    (k1, f1, o1), (k2, f2, o2), (k3, f3, o3) = pickle.loads(dump_results(items))
    assert (k1, f1, o1) == (7, False, 3)
    assert (k2, f2) == (8, True) and isinstance(o2, RuntimeError) and "driver state" in str(o2)
    assert (k3, f3) == (9, True) and isinstance(o3, RuntimeError) and "a result" in str(o3)


@pytest.mark.slow  # starts a database process: ~2 s of CPU
@pytest.mark.postgres
def test_the_worker_api_answers_alike_from_a_database_process(tmp_path):
    """Every status and message of the worker routes (good and bad requests) equal with the batches in a
    database process and on this process's thread."""
    from conftest import _service, drop_postgres_database, new_postgres_database

    exchanges = {}
    for process in (False, True):
        url = new_postgres_database()
        (tmp_path / str(process)).mkdir()
        gen = _service(url, tmp_path / str(process), dispatch_process=process)
        svc = next(gen)
        try:
            exchanges[process] = _exchange(svc, make_project(svc, n_tasks=3, redundancy=1))
            if process:
                assert svc.app.state.dispatcher._process._child.is_alive()
        finally:
            gen.close()
            drop_postgres_database(url)
    assert [s for s, _ in exchanges[True]] == [201, 422, 422, 422, 404, 403, 422, 200, 200, 409, 401, 404, 201, 201,
                                                201, 201, 200]
    assert _scrub(exchanges[True]) == _scrub(exchanges[False])


@pytest.mark.slow  # starts a database process: ~2 s of CPU
@pytest.mark.postgres
def test_a_call_that_cannot_reach_the_database_process_fails_alone(pg_notes):
    dispatcher = WorkerDispatcher(pg_notes, process=True)
    results = _gather(dispatcher, [(_insert, 1, "a"), (lambda tx: 1,), (_insert, 2, "b")])
    dispatcher.close()
    assert results[0] == 1 and results[2] == 2
    assert isinstance(results[1], TypeError) and "database process" in str(results[1])


def _answer_hooks_registered(tx) -> bool:
    from app.worker_core import hooks

    return hooks.HOOKS.completion is not None and hooks.HOOKS.gold_answered is not None \
        and bool(hooks.HOOKS.after_answer)


@pytest.mark.slow  # starts two database processes: ~7 s of CPU
@pytest.mark.postgres
def test_the_database_process_registers_what_the_app_registers(pg_notes):
    """The child answers adaptive, gold and build-stage tasks too: `child_setup` (the app passes
    `worker_hooks.install`) runs there first; without it the child has no after-answer hooks."""
    from app.services import worker_hooks

    with_setup = WorkerDispatcher(pg_notes, process=True, child_setup=worker_hooks.install)
    assert _gather(with_setup, [(_answer_hooks_registered,)]) == [True]
    with_setup.close()
    without = WorkerDispatcher(pg_notes, process=True)
    assert _gather(without, [(_answer_hooks_registered,)]) == [False]
    without.close()
