"""Durable jobs: consolidations, exports and build-stage transitions as leased rows of the `jobs` table.

Why a table in our own database and not a queue library (docs/jobs.md says more): the job must be
written in the same transaction as what asks for it (the consolidation row, the export row, the answer
that completes a stage), or a crash between the commit and the enqueue loses it; and a claim must be
a row lock of the database the work writes to (`FOR UPDATE SKIP LOCKED` on PostgreSQL, the write lock
on SQLite), so that two workers never run one job. A job is `queued → running → done | failed`; a
running job holds a lease that its worker's heartbeat renews. A lease that runs out means the worker
died: the job is claimed again (its handler is idempotent) or, after `max_attempts`, ends `failed` with
the reason. Transient errors (database unavailable, disk full) are retried with exponential backoff.
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import threading
import time
import uuid
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any, Callable

from sqlalchemy import and_, or_, select, update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.exc import DataError, DBAPIError, IntegrityError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from app import observability
from app.clock import utcnow
from app.models import Job
from app.statuses import JobStatus

log = logging.getLogger("crowdset.jobs")

QUEUED, RUNNING, DONE, FAILED = JobStatus.QUEUED, JobStatus.RUNNING, JobStatus.DONE, JobStatus.FAILED

# Waiting for the next poll is the only delay of a job enqueued where no one wakes the runner.
_WAKE = threading.Event()


def wake() -> None:
    """Tell this process's runners that a job may be waiting (they poll anyway)."""
    _WAKE.set()


# -- enqueuing ------------------------------------------------------------------------------------------

def _insert(dialect_name: str):
    return postgresql.insert(Job) if dialect_name == "postgresql" else sqlite.insert(Job)


def enqueue(session: Session, kind: str, key: str, payload: dict[str, Any], *, max_attempts: int = 3,
            delay: float = 0.0, requeue_finished: bool = False) -> int:
    """The id of the job `key` (made now, in the session's transaction; the caller commits).

    The same key twice is the same job: enqueuing is idempotent. With `requeue_finished` a job that is
    done or failed is queued again (a stage that completes a second time after a rejection)."""
    now = utcnow()
    values = dict(kind=kind, dedup_key=key, payload=payload, status=QUEUED, attempts=0, max_attempts=max_attempts,
                  run_after=now + timedelta(seconds=delay), progress=0.0, created_at=now)
    stmt = _insert(session.get_bind().dialect.name).values(**values)
    if requeue_finished:
        stmt = stmt.on_conflict_do_update(
            index_elements=["dedup_key"],
            set_=dict(status=QUEUED, attempts=0, error=None, run_after=values["run_after"], lease_owner=None,
                      lease_expires_at=None, finished_at=None, progress=0.0),
            where=Job.status.in_((DONE, FAILED)))
    else:
        stmt = stmt.on_conflict_do_nothing(index_elements=["dedup_key"])
    session.execute(stmt)
    return session.scalar(select(Job.id).where(Job.dedup_key == key))


# The hand-over from an answer's transaction: raw SQL on its cursor (no ORM, so a SQLite batch stays on
# the event loop), `{json:...}` and `:name` as app/worker_core/worker_sql.py writes them.
_STAGE_OPEN_SQL = "SELECT 1 FROM tasks WHERE project_id = :pid AND status <> 'complete' LIMIT 1"
_ENQUEUE_SQL = (
    "INSERT INTO jobs (kind, dedup_key, payload, status, attempts, max_attempts, run_after, progress, created_at) "
    "VALUES (:kind, :key, {json:payload}, 'queued', 0, :max_attempts, :now, 0, :now) "
    "ON CONFLICT (dedup_key) DO UPDATE SET status = 'queued', attempts = 0, error = NULL, "
    "run_after = excluded.run_after, lease_owner = NULL, lease_expires_at = NULL, finished_at = NULL, progress = 0 "
    "WHERE jobs.status IN ('done', 'failed')")


def advance_key(project_id: int) -> str:
    return f"advance:{project_id}"


def enqueue_advance_in(tx, project_id: int, max_attempts: int = 3) -> None:
    """In a worker transaction (`app.worker_core.worker_sql.WorkerTx`): queue the build's stage transition if
    the stage `project_id` has no open task left. The job commits with the answer, or neither does."""
    tx.cursor.execute(tx.dialect.sql(_STAGE_OPEN_SQL), {"pid": project_id})
    if tx.cursor.fetchone() is not None:
        return
    tx.cursor.execute(tx.dialect.sql(_ENQUEUE_SQL), {
        "kind": "advance", "key": advance_key(project_id), "payload": json.dumps({"project_id": project_id}),
        "max_attempts": max_attempts, "now": tx.dialect.when(utcnow())})
    wake()


# A coalesced job: one pending run per key however many answers ask for it. Asked for while it waits:
# nothing to do (its run will see what asked). While it runs: `rerun`, so that it runs once more after
# it ends (its run may have read the database before what asked committed). Done or failed: queued
# again. The SET expressions read the row as it was, so `jobs.status` is the status before this write.
_REQUEUED = {"status": "'queued'", "attempts": "0", "error": "NULL", "run_after": "excluded.run_after",
             "lease_owner": "NULL", "lease_expires_at": "NULL", "finished_at": "NULL", "progress": "0"}
_COALESCE_SQL = (
    "INSERT INTO jobs (kind, dedup_key, payload, status, attempts, max_attempts, run_after, progress, created_at, "
    "rerun) VALUES (:kind, :key, {json:payload}, 'queued', 0, :max_attempts, :now, 0, :now, :no) "
    "ON CONFLICT (dedup_key) DO UPDATE SET rerun = (jobs.status = 'running'), "
    + ", ".join(f"{column} = CASE WHEN jobs.status = 'running' THEN jobs.{column} ELSE {value} END"
                for column, value in _REQUEUED.items())
    + " WHERE jobs.status IN ('done', 'failed') OR (jobs.status = 'running' AND NOT jobs.rerun)")


def refit_key(project_id: int) -> str:
    return f"refit:{project_id}"


def gold_key(project_id: int, worker_id: int) -> str:
    return f"gold:{project_id}:{worker_id}"


def enqueue_coalesced_in(tx, kind: str, key: str, payload: dict[str, Any], max_attempts: int = 3) -> None:
    """In a worker transaction (`WorkerTx`) or a session's (`enqueue_coalesced`): ask for the job `key`,
    coalesced (`_COALESCE_SQL`). On PostgreSQL the statement locks the job's row until the answer commits,
    so a runner finishing that job sees the answer's rows or sees its `rerun`."""
    tx.cursor.execute(tx.dialect.sql(_COALESCE_SQL), {
        "kind": kind, "key": key, "payload": json.dumps(payload), "max_attempts": max_attempts,
        "now": tx.dialect.when(utcnow()), "no": False})
    wake()


def enqueue_coalesced(session: Session, kind: str, key: str, payload: dict[str, Any]) -> None:
    """`enqueue_coalesced_in` in a Session's transaction (the caller commits)."""
    from app.worker_core.worker_sql import WorkerTx

    enqueue_coalesced_in(WorkerTx(session.connection(), session), kind, key, payload)


def job_for(session: Session, key: str) -> Job | None:
    return session.scalar(select(Job).where(Job.dedup_key == key))


# -- handlers -------------------------------------------------------------------------------------------

@dataclass
class Context:
    """What a handler gets: sessions on the job's database, the service's settings and clock, and a way
    to report progress."""

    runner: "JobRunner"
    job_id: int

    def session(self, **kwargs) -> Session:
        return self.runner.sessionmaker(**kwargs)

    @property
    def settings(self):
        return self.runner.settings

    def now(self) -> datetime:
        return self.runner.clock()

    def progress(self, value: float) -> None:
        with self.runner.sessionmaker() as session:
            session.execute(update(Job).where(Job.id == self.job_id).values(progress=float(value)))
            session.commit()


@dataclass(frozen=True)
class Handler:
    """`run(ctx, payload)` does the work, idempotently; `failed(session, payload, reason)` records a final
    failure on the domain row (in the transaction that fails the job); `retrying` likewise for a retry."""

    run: Callable[[Context, dict], None]
    failed: Callable[[Session, dict, str], None] = lambda session, payload, reason: None
    retrying: Callable[[Session, dict, str], None] = lambda session, payload, reason: None


HANDLERS: dict[str, Handler] = {}


def handler(kind: str, **callbacks) -> Callable:
    def register(run):
        HANDLERS[kind] = Handler(run, **callbacks)
        return run
    return register


def is_transient(exc: BaseException) -> bool:
    """Errors that another attempt may not meet: the database unreachable or locked, the disk full."""
    if isinstance(exc, (IntegrityError, DataError)):
        return False
    import sqlite3

    if isinstance(exc, (OperationalError, sqlite3.OperationalError, TimeoutError, OSError)):
        return True
    if isinstance(exc, DBAPIError) and exc.connection_invalidated:
        return True
    from app.db import WriteLockBusy

    return isinstance(exc, WriteLockBusy)


def describe_error(exc: BaseException) -> str:
    text = str(getattr(exc, "orig", None) or exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"[:2000]


# -- running --------------------------------------------------------------------------------------------

class Stopping(BaseException):
    """Raised in a worker's main thread by SIGTERM: the job it runs goes back to the queue."""


class JobRunner:
    """Claims and runs jobs; many runners (threads, processes, machines) may share one database."""

    def __init__(self, sessionmaker_: sessionmaker, settings, clock: Callable[[], datetime] | None = None,
                 owner: str | None = None, tracer_provider=None):
        import app.jobs.handlers  # noqa: F401 - registers the kinds of job

        self.sessionmaker = sessionmaker_
        self.settings = settings
        self.clock = clock or utcnow
        self.owner = owner or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self.lease_seconds = float(getattr(settings, "job_lease_seconds", 60.0))
        self.poll_seconds = float(getattr(settings, "job_poll_seconds", 0.5))
        self.retry_base = float(getattr(settings, "job_retry_seconds", 2.0))
        self.max_attempts = int(getattr(settings, "job_max_attempts", 0) or 0)  # 0: each job's own
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_sweep = 0.0
        self.ran: list[int] = []  # ids of the jobs this runner finished (done or failed), in order
        self._tracer = None  # `telemetry`: a span per job run (app/telemetry.py)
        if getattr(settings, "telemetry", False):
            from app import telemetry

            self._tracer = telemetry.job_tracer(sessionmaker_.kw["bind"], tracer_provider)

    # claims ------------------------------------------------------------------------------------------
    def claim(self, job_id: int | None = None) -> Job | None:
        """Take one job (`job_id`, or the oldest runnable one): queued and due, or running with a lease
        that ran out. A job out of attempts is failed here, with why, instead of run again."""
        while True:
            if job_id is None and not self._any_due():
                return None
            with self.sessionmaker() as session:
                now = utcnow()
                expired = and_(Job.status == RUNNING, Job.lease_expires_at < now)
                if job_id is None:
                    where = or_(and_(Job.status == QUEUED, Job.run_after <= now), expired)
                else:  # asked for by id (the request that made it): due at once
                    where = and_(Job.id == job_id, or_(Job.status == QUEUED, expired))
                stmt = select(Job).where(where).order_by(Job.id).limit(1)
                if session.get_bind().dialect.name == "postgresql":
                    stmt = stmt.with_for_update(skip_locked=True)
                job = session.scalars(stmt).first()
                if job is None:
                    session.commit()
                    return None
                if job.status == RUNNING and job.attempts >= self._limit(job):
                    self._fail(session, job, f"stopped {job.attempts} time(s) without finishing: the worker "
                                             f"running it died or lost its lease ({job.lease_owner})")
                    session.commit()
                    if job_id is not None:
                        return None
                    continue
                job.status, job.lease_owner, job.rerun = RUNNING, self.owner, False
                job.lease_expires_at = now + timedelta(seconds=self.lease_seconds)
                job.attempts += 1
                job.started_at = job.started_at or now
                session.commit()
                return job

    def _any_due(self) -> bool:
        """A look without the write lock (an idle runner polls: on SQLite a claim is a write transaction)."""
        from app.db import read_only_bind

        now = utcnow()
        with self.sessionmaker() as session:
            session.bind = read_only_bind(session.get_bind())
            found = session.scalar(select(Job.id).where(or_(and_(Job.status == QUEUED, Job.run_after <= now),
                                                            and_(Job.status == RUNNING, Job.lease_expires_at < now)))
                                   .limit(1))
            session.commit()
        return found is not None

    def _limit(self, job: Job) -> int:
        return min(job.max_attempts, self.max_attempts) if self.max_attempts else job.max_attempts

    def _fail(self, session: Session, job: Job, reason: str) -> None:
        job.status, job.error, job.finished_at = FAILED, reason, utcnow()
        job.lease_owner, job.lease_expires_at = None, None
        handler_ = HANDLERS.get(job.kind)
        if handler_ is not None:
            handler_.failed(session, job.payload, reason)
        log.warning("job %s (%s) failed: %s", job.id, job.kind, reason)

    def _owned(self, session: Session, job_id: int) -> Job | None:
        stmt = select(Job).where(Job.id == job_id, Job.lease_owner == self.owner, Job.status == RUNNING)
        if session.get_bind().dialect.name == "postgresql":
            stmt = stmt.with_for_update()
        return session.scalars(stmt.execution_options(populate_existing=True)).first()

    # running -----------------------------------------------------------------------------------------
    def run_one(self, job_id: int | None = None) -> int | None:
        """Claim and run one job; its id, or None when there was nothing to run."""
        job = self.claim(job_id)
        if job is None:
            return None
        self.execute(job)
        return job.id

    def execute(self, job: Job) -> None:
        beat_stop = threading.Event()
        beat = threading.Thread(target=self._heartbeat, args=(job.id, beat_stop), daemon=True,
                                name=f"crowdset-job-{job.id}-heartbeat")
        beat.start()
        outcome: BaseException | None = None
        started = time.perf_counter()
        log.info("job %s (%s) started, attempt %s", job.id, job.kind, job.attempts,
                 extra={"job_id": job.id, "job_kind": job.kind})
        span = contextlib.nullcontext() if self._tracer is None else self._tracer.start_as_current_span(
            f"job {job.kind}", attributes={"crowdset.job.id": job.id, "crowdset.job.kind": job.kind,
                                           "crowdset.job.attempt": job.attempts})
        try:
            with span:
                handler_ = HANDLERS.get(job.kind)
                if handler_ is None:
                    raise LookupError(f"no handler for jobs of kind {job.kind!r}")
                handler_.run(Context(self, job.id), dict(job.payload))
        except Exception as exc:  # noqa: BLE001 - every failure is recorded on the job
            outcome = exc
        except BaseException:  # SIGTERM or Ctrl-C: not the job's fault, give it back as it was
            beat_stop.set()
            self._give_back(job.id)
            raise
        finally:
            beat_stop.set()
        seconds = time.perf_counter() - started
        observability.job_finished(job.kind, "failed" if outcome is not None else "done", seconds)
        log.info("job %s (%s) %s in %.2f s", job.id, job.kind, "failed" if outcome is not None else "done", seconds,
                 extra={"job_id": job.id, "job_kind": job.kind, "outcome": "failed" if outcome else "done",
                        "duration_s": round(seconds, 3)})
        self._finish(job, outcome)

    def _finish(self, job: Job, outcome: BaseException | None) -> None:
        for attempt in range(5):  # the database may be briefly unavailable (the reason it failed)
            try:
                with self.sessionmaker() as session:
                    owned = self._owned(session, job.id)
                    if owned is None:  # the lease was lost meanwhile: whoever holds it now decides
                        session.commit()
                        log.warning("job %s: lease lost before it finished", job.id)
                        return
                    if outcome is None and owned.rerun:  # asked for again while it ran: once more
                        owned.status, owned.attempts, owned.error, owned.rerun = QUEUED, 0, None, False
                        owned.run_after, owned.progress = utcnow(), 0.0
                        owned.lease_owner, owned.lease_expires_at = None, None
                        wake()
                    elif outcome is None:
                        owned.status, owned.progress, owned.error = DONE, 1.0, None
                        owned.finished_at = utcnow()
                        owned.lease_owner, owned.lease_expires_at = None, None
                    elif is_transient(outcome) and owned.attempts < self._limit(owned):
                        delay = self.retry_base * 2 ** (owned.attempts - 1)
                        reason = f"attempt {owned.attempts} of {owned.max_attempts} failed " \
                                 f"({describe_error(outcome)}); " \
                                 f"retrying in {delay:g} s"
                        owned.status, owned.error, owned.rerun = QUEUED, reason, False
                        owned.run_after = utcnow() + timedelta(seconds=delay)
                        owned.lease_owner, owned.lease_expires_at = None, None
                        HANDLERS[owned.kind].retrying(session, owned.payload, reason)
                    else:
                        self._fail(session, owned, describe_error(outcome))
                    session.commit()
                    self.ran.append(job.id)
                    return
            except Exception as exc:  # noqa: BLE001 - a full disk, the database gone: try again
                log.warning("job %s: could not record its outcome (%s); trying again", job.id, exc)
                time.sleep(min(0.5 * 2 ** attempt, 5))
        # Left running: its lease runs out and another claim decides.

    def _give_back(self, job_id: int) -> None:
        try:
            with self.sessionmaker() as session:
                owned = self._owned(session, job_id)
                if owned is not None:
                    owned.status, owned.lease_owner, owned.lease_expires_at = QUEUED, None, None
                    owned.attempts -= 1
                    owned.run_after = utcnow()
                session.commit()
        except Exception:  # noqa: BLE001 - its lease runs out instead
            log.exception("job %s: could not give it back", job_id)

    def _heartbeat(self, job_id: int, stop: threading.Event) -> None:
        every = max(self.lease_seconds / 4, 0.05)
        while not stop.wait(every):
            try:
                with self.sessionmaker() as session:
                    session.execute(update(Job).where(Job.id == job_id, Job.lease_owner == self.owner)
                                    .values(lease_expires_at=utcnow() + timedelta(seconds=self.lease_seconds)))
                    session.commit()
            except Exception as exc:  # noqa: BLE001 - the next beat tries again
                log.warning("job %s: heartbeat failed: %s", job_id, exc)

    # the loop ----------------------------------------------------------------------------------------
    def sweep(self) -> None:
        """Queue the stage transitions that no answer queued (a stage completed by a review, a race), and
        the refits of tasks that wait for a decision with no job (adaptive redundancy turned on later)."""
        from app.services import builds, refits

        with self.sessionmaker() as session:
            for project_id in builds.complete_current_stages(session):
                enqueue(session, "advance", advance_key(project_id), {"project_id": project_id},
                        requeue_finished=True)
            for project_id in refits.projects_awaiting(session):
                enqueue_coalesced(session, "refit", refit_key(project_id), {"project_id": project_id})
            session.commit()

    def run_forever(self, stop: threading.Event | None = None) -> None:
        stop = stop or self._stop
        while not stop.is_set():
            try:
                if time.monotonic() - self._last_sweep > max(self.poll_seconds * 20, 5.0):
                    self._last_sweep = time.monotonic()
                    self.sweep()
                if self.run_one() is not None:
                    continue
            except Stopping:
                raise
            except Exception:  # noqa: BLE001 - the database may be down: keep the worker alive
                log.exception("job runner: claim failed; trying again")
                stop.wait(min(self.poll_seconds * 4, 5))
                continue
            _WAKE.wait(self.poll_seconds)
            _WAKE.clear()

    def start(self) -> None:
        """Run jobs on a thread of this process (`crowdset serve`'s in-process worker)."""
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self.run_forever, name="crowdset-jobs", daemon=True)
            self._thread.start()

    def close(self, timeout: float = 5.0) -> None:
        self._stop.set()
        wake()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None


def wait_for(session_factory: sessionmaker, job_id: int, timeout: float = 30.0) -> Job:
    """The job once it is done or failed (for the CLI and tests)."""
    deadline = time.monotonic() + timeout
    while True:
        with session_factory() as session:
            job = session.get(Job, job_id)
            session.commit()
        if job.status in (DONE, FAILED) or time.monotonic() > deadline:
            return job
        time.sleep(0.05)


# -- the web process's side ------------------------------------------------------------------------------

def start_delay(state) -> float:
    """How long a job made by a request waits before any runner may take it: the request's own process
    runs it at once (`run_here`) when it has a runner, others take it only if that process died."""
    return float(state.settings.job_kick_grace) if getattr(state, "job_runner", None) is not None else 0.0


def run_here(state, job_id: int) -> None:
    """Run the job on this process's runner now (a background task of the request that made it)."""
    runner = getattr(state, "job_runner", None)
    if runner is not None:
        runner.run_one(job_id)


def wait_while_running(session_factory: sessionmaker, job_id: int, timeout: float = 30.0) -> None:
    """Return once the job is not running (another runner of this process may hold it: a stage transition
    fits without the write lock, so a reader no longer queues behind it)."""
    from app.db import read_only_bind

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with session_factory() as session:
            session.bind = read_only_bind(session.get_bind())  # a look, not a write transaction
            status = session.scalar(select(Job.status).where(Job.id == job_id))
            session.commit()
        if status != RUNNING:
            return
        time.sleep(0.05)
