"""After-answer work as jobs: an adaptive project's decisions (the refit job) and the gold check (the gold
job) end as the plain path that ran them inside the answer's transaction, on SQLite and PostgreSQL.

Differential: two databases seeded alike play one deterministic crowd (who leases, what they answer, which
gold task comes when), one with `inline=True` (the plain path), one with the jobs run after each answer.
Same answers, same closures and required answers, same risks, same workers blocked. Then the jobs run late
(a runner on a thread, many answers between its runs): no task is ever leased past its required answers or
its `max_votes`, and every task ends decided."""
from __future__ import annotations

import random
from datetime import timedelta

import pytest
import sqlalchemy as sa
from support import depth_payload, open_worker_session

from app.clock import utcnow
from app.db import make_engine, make_sessionmaker
from app.jobs import JobRunner
from app.models import Job, Task, Worker
from app.services import projects, worker_hooks
from app.services.errors import ServiceError
from app.settings import Settings
from app.worker_core import answering, leasing
from app.worker_core.requests import LeaseRequest
from app.worker_core.worker_sql import RetryLater, WorkerTx

N_TASKS = 24
N_WORKERS = 8
LIARS = {6, 7}  # always answer the wrong side: the gold check blocks them
ADAPTIVE = {"min_votes": 2, "max_votes": 4, "min_risk": 0.15}
GOLD = {"gold_rate": 0.3, "gold_min_accuracy": 0.6, "gold_min_answers": 2}


@pytest.fixture
def plain_path_restored():
    yield
    worker_hooks.install()  # the process-wide hooks as every other test expects them


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def twin_urls(request, tmp_path, sqlite_template):
    if request.param == "sqlite":
        from conftest import migrated_sqlite_url

        yield [migrated_sqlite_url(sqlite_template, tmp_path / f"db{i}.db") for i in range(2)]
    else:
        from conftest import drop_postgres_database, new_postgres_database

        urls = [new_postgres_database(), new_postgres_database()]
        yield urls
        for url in urls:
            drop_postgres_database(url)


def _seed(make_session, now, *, adaptive: dict | None, config: dict) -> tuple[int, dict[int, str]]:
    """A project of N_TASKS depth tasks (every fourth a gold one) and a session per worker."""
    with make_session() as session:
        project = projects.create_project(session, name="jobs", kind="pairwise_depth", redundancy=2,
                                          lease_seconds=600, adaptive=adaptive, instructions=None, config=config,
                                          now=now, commit=False, identity="open")
        projects.add_tasks(session, project, [
            {"external_id": f"t{i}", "payload": depth_payload(i),
             **({"gold": {"closer": i % 2}} if config.get("gold_rate") and i % 4 == 0 else {})}
            for i in range(N_TASKS)], now, commit=False)
        session.commit()
        pid = project.id
    with make_session() as session:
        return pid, {w: open_worker_session(session, pid, f"w{w}", now) for w in range(N_WORKERS)}


def _answer_of(seed: int, task_external: str, worker: int) -> dict:
    truth = int(task_external[1:]) % 2
    if worker in LIARS:
        return {"closer": 1 - truth}
    # Honest workers know the gold tasks (every fourth) and are right on 80 % of the others.
    right = int(task_external[1:]) % 4 == 0 or random.Random(f"{seed}:{task_external}:{worker}").random() < 0.8
    return {"closer": truth if right else 1 - truth}


def _play(make_session, pid, credentials, seed: int, after_each=lambda: None, max_steps: int = 2000) -> int:
    """The crowd: workers in a fixed order lease and answer until nothing is left for any of them."""
    order = random.Random(seed)
    now = utcnow()
    active = list(range(N_WORKERS))
    step = answered = 0
    while active and step < max_steps:
        step += 1
        worker = active[order.randrange(len(active))]
        with make_session() as session:
            try:
                lease = leasing.lease_next(session, pid, credentials[worker], now,
                                           rng=random.Random(seed * 7919 + step))
            except ServiceError:  # blocked
                lease = None
        if lease is None:
            active.remove(worker)
            continue
        with make_session() as session:
            answering.submit_answer(session, lease.assignment_id, lease.submit_token,
                                    _answer_of(seed, lease.external_id, worker), None, 4000, now, 0.0,
                                    credentials[worker])
        answered += 1
        after_each()
    return answered


def _state(engine) -> dict:
    with engine.connect() as conn:
        q = lambda text: sorted(tuple(r) for r in conn.execute(sa.text(text)).all())  # noqa: E731
        return {
            "tasks": q("SELECT external_id, status, answers_count, required_answers, risk FROM tasks"),
            "answers": q("SELECT t.external_id, w.external_id, CAST(a.answer AS TEXT) FROM answers a "
                         "JOIN tasks t ON t.id = a.task_id JOIN workers w ON w.id = a.worker_id"),
            "workers": q("SELECT external_id, blocked, blocked_reason FROM workers"),
        }


def _run_jobs(runner: JobRunner) -> None:
    while runner.run_one() is not None:
        pass


@pytest.mark.parametrize("case", ["adaptive", "gold", "adaptive+gold"])
def test_jobs_after_each_answer_end_as_the_inline_path(case, twin_urls, plain_path_restored):
    adaptive = ADAPTIVE if "adaptive" in case else None
    config = GOLD if "gold" in case else {}
    engines = [make_engine(url) for url in twin_urls]
    try:
        makers = [make_sessionmaker(engine) for engine in engines]
        seeded = [_seed(m, utcnow(), adaptive=adaptive, config=config) for m in makers]
        worker_hooks.install(inline=True)
        inline = _play(makers[0], *seeded[0], seed=3)
        worker_hooks.install(inline=False)
        runner = JobRunner(makers[1], Settings(database_url=twin_urls[1]))
        jobs = _play(makers[1], *seeded[1], seed=3, after_each=lambda: _run_jobs(runner))
        assert inline == jobs >= N_TASKS * 2
        plain, with_jobs = _state(engines[0]), _state(engines[1])
        assert with_jobs == plain
        assert all(status == "complete" for _, status, *_ in plain["tasks"])
        if adaptive:  # the model asked for more votes on some tasks and stopped early on others
            assert {required for *_, required, _ in plain["tasks"]} >= {2, 3}
        if config:
            blocked = {w for w, blocked, _ in plain["workers"] if blocked}
            assert blocked and blocked <= {f"w{w}" for w in LIARS}
        with makers[1]() as session:
            kinds = dict(session.execute(sa.select(Job.kind, sa.func.count()).group_by(Job.kind)).all())
            gold_answers, gold_workers = session.execute(sa.text(
                "SELECT count(*), count(DISTINCT a.worker_id) FROM answers a JOIN tasks t ON t.id = a.task_id "
                "WHERE t.is_gold")).one()
        # Coalesced: one refit job a project, one gold job a worker, however many answers asked for them.
        assert kinds.get("refit", 0) == (1 if adaptive else 0)
        assert kinds.get("gold", 0) == gold_workers < (gold_answers if config else 1)
    finally:
        for engine in engines:
            engine.dispose()


def test_late_jobs_never_over_lease_and_every_task_ends_decided(database_url, plain_path_restored):
    """The refit job runs on a thread while the crowd answers, so decisions lag behind the answers: a
    task waiting for its decision is never leased, none gets more answers than it requires or than
    `max_votes`, and at the end every task is complete with its counts exact."""
    engine = make_engine(database_url)
    runner = JobRunner(make_sessionmaker(engine), Settings(database_url=database_url, job_poll_seconds=0.05))
    try:
        make_session = make_sessionmaker(engine)
        pid, credentials = _seed(make_session, utcnow(), adaptive=ADAPTIVE, config={})
        worker_hooks.install(inline=False)
        over: list = []

        def check():
            with engine.connect() as conn:
                over.extend(conn.execute(sa.text(
                    "SELECT t.id FROM tasks t WHERE t.answers_count + (SELECT count(*) FROM assignments l "
                    "WHERE l.task_id = t.id AND l.status = 'leased' AND l.expires_at > :now) > t.required_answers "
                    "OR t.required_answers > :max"), {"now": utcnow() - timedelta(seconds=1),
                                                      "max": ADAPTIVE["max_votes"]}).all())

        runner.start()
        _play(make_session, pid, credentials, seed=5, after_each=check)
        runner.close()
        assert over == []
        _run_jobs(runner)
        with make_session() as session:
            tasks = session.scalars(sa.select(Task).where(Task.project_id == pid)).all()
            counted = dict(session.execute(sa.text(
                "SELECT task_id, count(*) FROM assignments WHERE status IN ('submitted', 'approved') "
                "GROUP BY task_id")).all())
            assert session.scalar(sa.select(sa.func.count()).select_from(Worker)) == N_WORKERS
        assert all(t.status == "complete" for t in tasks)
        assert all(t.answers_count == counted.get(t.id, 0) <= t.required_answers <= ADAPTIVE["max_votes"]
                   for t in tasks)
    finally:
        runner.close()
        engine.dispose()


def test_a_refit_asked_for_while_it_runs_runs_once_more(sqlite_url, plain_path_restored):
    """Coalescing loses nothing: an answer that waits for a decision while the project's refit job is
    running marks it `rerun`, and the job is queued again when it ends instead of done."""
    engine = make_engine(sqlite_url)
    try:
        make_session = make_sessionmaker(engine)
        pid, credentials = _seed(make_session, utcnow(), adaptive=ADAPTIVE, config={})
        worker_hooks.install(inline=False)
        runner = JobRunner(make_session, Settings(database_url=sqlite_url))
        now = utcnow()
        for worker in (0, 1):  # both answer the same first task: it waits for its decision
            with make_session() as session:
                lease = leasing.lease_next(session, pid, credentials[worker], now)
                answering.submit_answer(session, lease.assignment_id, lease.submit_token, {"closer": 1}, None,
                                        4000, now, 0.0, credentials[worker])
        job = runner.claim()
        assert job is not None and job.kind == "refit"
        for worker in (2, 3):  # meanwhile a second task comes to wait, while the job runs
            with make_session() as session:
                lease = leasing.lease_next(session, pid, credentials[worker], now)
                answering.submit_answer(session, lease.assignment_id, lease.submit_token, {"closer": 1}, None,
                                        4000, now, 0.0, credentials[worker])
        with make_session() as session:
            assert session.get(Job, job.id).rerun is True
        runner.execute(job)
        with make_session() as session:
            again = session.get(Job, job.id)
            assert (again.status, again.rerun) == ("queued", False)
        _run_jobs(runner)
        with make_session() as session:
            waiting = session.scalar(sa.select(sa.func.count()).select_from(Task).where(
                Task.project_id == pid, Task.status == "open", Task.answers_count >= Task.required_answers))
            assert waiting == 0 and session.get(Job, job.id).status == "done"
    finally:
        engine.dispose()


def test_a_failed_gold_worker_is_blocked_by_the_job_and_a_rerun_changes_nothing(database_url,
                                                                               plain_path_restored):
    """The gold check lags by one job: after the answers that show a worker below the threshold they are
    not blocked yet; once the gold job ran they are, and leasing refuses them. A runner that died with the
    job (its lease ran out) and a second run of it leave the same block and reason."""
    engine = make_engine(database_url)
    try:
        make_session = make_sessionmaker(engine)
        pid, credentials = _seed(make_session, utcnow(), adaptive=None,
                                 config={"gold_rate": 1.0, "gold_min_accuracy": 0.6, "gold_min_answers": 2})
        worker_hooks.install(inline=False)
        now = utcnow()
        liar = 6
        for _ in range(2):
            with make_session() as session:
                lease = leasing.lease_next(session, pid, credentials[liar], now, rng=random.Random(0))
                answering.submit_answer(session, lease.assignment_id, lease.submit_token,
                                        _answer_of(0, lease.external_id, liar), None, 4000, now, 0.0,
                                        credentials[liar])
        with make_session() as session:
            assert session.scalar(sa.select(Worker.blocked).where(Worker.external_id == f"w{liar}")) is False
        dead = JobRunner(make_session, Settings(database_url=database_url, job_lease_seconds=0.05))
        job = dead.claim()  # ... and its process dies before running it
        assert job is not None and job.kind == "gold"
        with make_session() as session:
            session.execute(sa.update(Job).where(Job.id == job.id).values(lease_expires_at=now - timedelta(seconds=1)))
            session.commit()
        runner = JobRunner(make_session, Settings(database_url=database_url))
        assert runner.run_one() == job.id
        with make_session() as session:
            blocked, reason = session.execute(sa.select(Worker.blocked, Worker.blocked_reason)
                                              .where(Worker.external_id == f"w{liar}")).one()
            done = session.get(Job, job.id)
            assert blocked and "gold accuracy 0/2" in reason and (done.status, done.attempts) == ("done", 2)
        from app.jobs import Context
        from app.jobs.handlers import gold_job

        gold_job(Context(runner, job.id), dict(job.payload))  # a rerun, as after a crash past its commit
        with make_session() as session:
            assert session.execute(sa.select(Worker.blocked, Worker.blocked_reason)
                                   .where(Worker.external_id == f"w{liar}")).one() == (True, reason)
            with pytest.raises(ServiceError):
                leasing.lease_next(session, pid, credentials[liar], now)
    finally:
        engine.dispose()


def test_lease_waits_for_a_pending_decision_instead_of_saying_nothing_left(sqlite_url, plain_path_restored):
    """The last task waits for its decision: a third worker's lease is told to retry (RetryLater: the group
    commit runs it again a few ms later) instead of a 204 that would send them away, and once the refit job
    ran it gets the slot the model added."""
    engine = make_engine(sqlite_url)
    try:
        make_session = make_sessionmaker(engine)
        with make_session() as session:
            project = projects.create_project(session, name="one", kind="pairwise_depth", redundancy=2,
                                              lease_seconds=600, adaptive={"min_votes": 2, "max_votes": 3,
                                                                           "min_risk": 0.0001},
                                              instructions=None, config={}, now=utcnow(), commit=False,
                                              identity="open")
            projects.add_tasks(session, project, [{"external_id": "t0", "payload": depth_payload(0)}], utcnow(),
                               commit=False)
            session.commit()
            pid = project.id
        with make_session() as session:
            credentials = {w: open_worker_session(session, pid, f"w{w}", utcnow()) for w in range(3)}
        worker_hooks.install(inline=False)
        now = utcnow()
        for worker, closer in ((0, 1), (1, 0)):  # they disagree: the model will want a third vote
            with make_session() as session:
                lease = leasing.lease_next(session, pid, credentials[worker], now)
                answering.submit_answer(session, lease.assignment_id, lease.submit_token, {"closer": closer},
                                        None, 4000, now, 0.0, credentials[worker])
        with make_session() as session:  # before the job: not "nothing left" but "again in a moment"
            with pytest.raises(RetryLater):
                leasing.lease_in(WorkerTx(session.connection(), session), LeaseRequest(pid, credentials[2], now))
            session.rollback()
        _run_jobs(JobRunner(make_session, Settings(database_url=sqlite_url)))
        with make_session() as session:
            got = leasing.lease_next(session, pid, credentials[2], now)
            assert got is not None and got.external_id == "t0"
            assert leasing.lease_next(session, pid, credentials[0], now) is None  # decided, they had it: 204
    finally:
        engine.dispose()
