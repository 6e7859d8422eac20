"""Leasing, answering and returning: the part of a crowd service that must never over-assign.

Invariant: for every task, `active leases + counted answers <= required_answers`, and a worker holds at
most one assignment per task. PostgreSQL: candidate task rows are locked with FOR UPDATE SKIP LOCKED and
the slot count is re-read after the lock (a fresh READ COMMITTED snapshot); SQLite: every write
transaction is BEGIN IMMEDIATE (see app/db.py), so the whole lease runs alone.
"""
from __future__ import annotations

import random
import time
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from pydantic import ValidationError
from sqlalchemy import and_, exists, func, or_, select, update
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from annotation_tasks import AnswerInvalid, get_kind
from app.models import Answer, Assignment, Project, Task, Worker
from app.security import hash_token, new_assignment_id, new_submit_token, receipt_for, token_matches
from app.services.errors import Conflict, Forbidden, Invalid, NotFound

COUNTED = ("submitted", "approved")
CANDIDATES_PER_ROUND = 8
MAX_LEASE_ROUNDS = 200


@dataclass
class Lease:
    assignment_id: str
    submit_token: str
    expires_at: datetime
    task_id: int
    kind: str
    payload: dict[str, Any]
    project_id: int
    external_id: str | None = None


@dataclass
class SubmitResult:
    status: str
    receipt: str
    task_complete: bool
    duplicate: bool = False
    project_id: int | None = None


# The two hot paths (lease, answer) run as SQLAlchemy Core statements on the session's connection: the
# ORM's identity map and unit of work cost more than the SQL itself at hundreds of requests per second.
TASKS, ASSIGNMENTS, PROJECTS = Task.__table__, Assignment.__table__, Project.__table__
WORKERS, ANSWERS = Worker.__table__, Answer.__table__


def _is_postgres(session: Session) -> bool:
    return session.get_bind().dialect.name == "postgresql"


def _for_update(stmt, session: Session, skip_locked: bool = False):
    if _is_postgres(session):
        return stmt.with_for_update(skip_locked=skip_locked)
    return stmt


def _worker_row(session: Session, source: str, external_id: str, now: datetime):
    """(id, blocked, flagged) of a worker, created on first sight."""
    if not external_id or len(external_id) > 200:
        raise Invalid("worker_id must be 1 to 200 characters")
    conn = session.connection()
    query = select(WORKERS.c.id, WORKERS.c.blocked, WORKERS.c.flagged).where(
        WORKERS.c.source == source, WORKERS.c.external_id == external_id)
    found = conn.execute(query).first()
    if found is not None:  # the common case: one indexed read, no write
        return found
    insert = pg_insert if _is_postgres(session) else sqlite_insert
    conn.execute(
        insert(WORKERS)
        .values(source=source, external_id=external_id, blocked=False, flagged=False, skill={}, created_at=now)
        .on_conflict_do_nothing(index_elements=["source", "external_id"])
    )
    return conn.execute(query).one()


def get_or_create_worker(session: Session, source: str, external_id: str, now: datetime) -> Worker:
    return session.get(Worker, _worker_row(session, source, external_id, now).id)


def used_slots(session: Session, task_id: int, now: datetime, exclude_assignment: str | None = None) -> int:
    """Active leases plus counted answers of a task, read fresh (never from the identity map)."""
    a = ASSIGNMENTS.c
    cond = [a.task_id == task_id, or_(a.status.in_(COUNTED), and_(a.status == "leased", a.expires_at > now))]
    if exclude_assignment is not None:
        cond.append(a.id != exclude_assignment)
    return session.connection().execute(select(func.count()).select_from(ASSIGNMENTS).where(*cond)).scalar() or 0


def _active_leases_subquery(now: datetime):
    a = ASSIGNMENTS.c
    return (
        select(func.count()).select_from(ASSIGNMENTS)
        .where(a.task_id == TASKS.c.id, a.status == "leased", a.expires_at > now)
        .correlate(TASKS).scalar_subquery()
    )


def lease_next(session: Session, project_id: int, source: str, external_id: str, now: datetime,
               rng: random.Random | None = None) -> Lease | None:
    """Lease the next task of a project to a worker, or None when nothing is left for them."""
    conn = session.connection()
    project = conn.execute(select(PROJECTS.c.kind, PROJECTS.c.lease_seconds, PROJECTS.c.status, PROJECTS.c.config)
                           .where(PROJECTS.c.id == project_id)).first()
    if project is None:
        raise NotFound(f"project {project_id} not found")
    worker = _worker_row(session, source, external_id, now)
    if worker.blocked:
        session.commit()
        raise Forbidden(f"worker {external_id!r} is blocked from this service")
    if project.status != "active":
        session.commit()
        return None
    t, a = TASKS.c, ASSIGNMENTS.c

    # A worker who reloads the page resumes the lease they hold instead of taking a second slot.
    held = conn.execute(
        select(a.id, a.task_id, a.expires_at, t.payload, t.external_id).join(TASKS, t.id == a.task_id)
        .where(a.project_id == project_id, a.worker_id == worker.id, a.status == "leased", a.expires_at > now)
        .order_by(a.leased_at).limit(1)
    ).first()
    if held is not None:
        token = new_submit_token()
        conn.execute(update(ASSIGNMENTS).where(a.id == held.id).values(submit_token_hash=hash_token(token)))
        session.commit()
        return Lease(held.id, token, held.expires_at, held.task_id, project.kind, held.payload, project_id,
                     held.external_id)

    gold_rate = float((project.config or {}).get("gold_rate", 0) or 0)
    prefer_gold = gold_rate > 0 and (rng or random).random() < gold_rate
    orders = ([t.is_gold.desc()] if prefer_gold else [t.is_gold.asc()] if gold_rate > 0 else [])
    orders += [t.answers_count.desc(), t.id]
    # On SQLite the whole lease runs alone (BEGIN IMMEDIATE): the candidate query is already exact. On
    # PostgreSQL the locked rows are counted again with a fresh snapshot.
    recount = _is_postgres(session)

    skip: set[int] = set()
    for attempt in range(MAX_LEASE_ROUNDS):
        mine = exists().where(a.task_id == t.id, a.worker_id == worker.id)
        stmt = (
            select(t.id, t.required_answers, t.payload, t.external_id)
            .where(t.project_id == project_id, t.status == "open", ~mine,
                   t.answers_count + _active_leases_subquery(now) < t.required_answers)
            .order_by(*orders)
            .limit(CANDIDATES_PER_ROUND)
        )
        if skip:
            stmt = stmt.where(t.id.not_in(skip))
        rows = conn.execute(_for_update(stmt, session, skip_locked=True)).all()
        for task_id, required, payload, task_external_id in rows:
            if recount and used_slots(session, task_id, now) >= required:
                skip.add(task_id)
                continue
            token = new_submit_token()
            assignment_id = new_assignment_id()
            expires_at = now + timedelta(seconds=project.lease_seconds)
            try:
                # An expired or returned assignment of this worker on this task never comes back.
                conn.execute(ASSIGNMENTS.insert().values(
                    id=assignment_id, project_id=project_id, task_id=task_id, worker_id=worker.id, status="leased",
                    submit_token_hash=hash_token(token), leased_at=now, expires_at=expires_at))
            except IntegrityError:
                # The same worker leased this task from another request at the same moment.
                session.rollback()
                return lease_next(session, project_id, source, external_id, now, rng)
            session.commit()
            return Lease(assignment_id, token, expires_at, task_id, project.kind, payload, project_id,
                         task_external_id)
        if len(rows) == CANDIDATES_PER_ROUND:
            continue  # every candidate of this round was full; look further
        # Nothing unlocked is left. Tasks locked by other leases in flight may still have a slot once those
        # commit: only answer "nothing left" when no eligible task exists at all.
        session.commit()
        if session.connection().execute(stmt.limit(1)).first() is None:
            session.commit()
            return None
        session.commit()
        conn = session.connection()
        time.sleep(min(0.002 * (attempt + 1), 0.05))
    raise Conflict("the service is busy: try again")


def _load_assignment(session: Session, assignment_id: str, submit_token: str | None) -> Assignment:
    if len(assignment_id) > 64:
        raise NotFound("assignment not found")
    assignment = session.get(Assignment, assignment_id)
    if assignment is None:
        raise NotFound(f"assignment {assignment_id} not found")
    if not submit_token or not token_matches(submit_token, assignment.submit_token_hash):
        raise Forbidden("submit_token does not belong to this assignment")
    return assignment


def validate_answer(kind_name: str, payload: dict, answer: Any) -> dict:
    """The answer as stored: parsed by the kind's schema and checked against the payload."""
    kind = get_kind(kind_name)
    try:
        parsed = kind.parse_answer(payload, answer)
    except ValidationError as exc:
        raise Invalid([
            {"loc": ["body", "answer", *err["loc"]], "msg": err["msg"], "type": err["type"]}
            for err in exc.errors(include_url=False, include_context=False, include_input=False)
        ]) from None
    except AnswerInvalid as exc:
        loc = ["body", "answer"] + ([exc.field] if exc.field else [])
        raise Invalid([{"loc": loc, "msg": exc.message, "type": "answer_invalid"}]) from None
    return parsed.model_dump(mode="json")


def submit_answer(session: Session, assignment_id: str, submit_token: str, answer: Any,
                  client_submission_id: str | None, active_ms: int | None, now: datetime,
                  min_seconds_on_task: float = 0.0) -> SubmitResult:
    if len(assignment_id) > 64:
        raise NotFound("assignment not found")
    conn = session.connection()
    a, t, w = ASSIGNMENTS.c, TASKS.c, WORKERS.c
    row = conn.execute(
        select(a.id, a.status, a.submit_token_hash, a.task_id, a.worker_id, a.project_id, a.leased_at, a.expires_at,
               w.blocked, w.flagged).join(WORKERS, w.id == a.worker_id).where(a.id == assignment_id)
    ).first()
    if row is None:
        raise NotFound(f"assignment {assignment_id} not found")
    if not submit_token or not token_matches(submit_token, row.submit_token_hash):
        raise Forbidden("submit_token does not belong to this assignment")
    receipt = receipt_for(row.id, row.submit_token_hash)
    if row.status in ("submitted", "approved", "rejected"):
        stored = conn.execute(select(ANSWERS.c.client_submission_id, t.status).join(TASKS, t.id == ANSWERS.c.task_id)
                              .where(ANSWERS.c.assignment_id == row.id)).first()
        if stored is not None and client_submission_id and stored.client_submission_id == client_submission_id:
            session.commit()
            return SubmitResult("submitted", receipt, stored.status == "complete", duplicate=True,
                                project_id=row.project_id)
        raise Conflict("this assignment was already answered")
    if row.status == "returned":
        raise Conflict("this assignment was returned; lease a new task")
    if row.blocked:
        raise Forbidden("this worker is blocked from this service")

    task = conn.execute(_for_update(
        select(t.id, t.payload, t.status, t.required_answers, t.answers_count, t.is_gold).where(t.id == row.task_id),
        session)).one()
    project = conn.execute(select(PROJECTS.c.kind, PROJECTS.c.adaptive).where(PROJECTS.c.id == row.project_id)).one()
    stored_answer = validate_answer(project.kind, task.payload, answer)

    if row.status == "expired" or row.expires_at <= now:
        # A late answer keeps its slot only if nobody took the slot meanwhile.
        if task.status != "open" or used_slots(session, task.id, now, exclude_assignment=row.id) \
                + 1 > task.required_answers:
            conn.execute(update(ASSIGNMENTS).where(a.id == row.id).values(status="expired"))
            session.commit()
            raise Conflict("the lease expired and its slot was given to another worker")

    flagged_fast = bool(min_seconds_on_task and active_ms is not None and active_ms < min_seconds_on_task * 1000)
    conn.execute(ANSWERS.insert().values(
        assignment_id=row.id, project_id=row.project_id, task_id=task.id, worker_id=row.worker_id,
        answer=stored_answer, client_submission_id=client_submission_id, started_at=row.leased_at,
        submitted_at=now, active_ms=active_ms, flagged_fast=flagged_fast))
    conn.execute(update(ASSIGNMENTS).where(a.id == row.id).values(status="submitted", submitted_at=now))
    if flagged_fast and not row.flagged:
        conn.execute(update(WORKERS).where(w.id == row.worker_id).values(
            flagged=True, flag_reason=f"answered in {active_ms} ms (minimum {min_seconds_on_task:g} s)"))
    from app.services import gold, redundancy  # late import: both depend on consolidation

    answers_count = task.answers_count + 1
    status, required = redundancy.next_state(session, row.project_id, task.id, answers_count,
                                             task.required_answers, bool(project.adaptive))
    conn.execute(update(TASKS).where(t.id == task.id).values(answers_count=answers_count, status=status,
                                                             required_answers=required))
    if task.is_gold:
        gold.enforce_gold_threshold(session, session.get(Project, row.project_id),
                                    session.get(Worker, row.worker_id))
    session.commit()
    return SubmitResult("submitted", receipt, status == "complete", project_id=row.project_id)


def return_assignment(session: Session, assignment_id: str, submit_token: str) -> None:
    assignment = _load_assignment(session, assignment_id, submit_token)
    if assignment.status != "leased":
        raise Conflict(f"assignment is {assignment.status}; only a leased assignment can be returned")
    assignment.status = "returned"
    session.commit()


def expire_leases(session: Session, now: datetime) -> int:
    """Mark leases past their expiry (housekeeping: correctness never depends on it)."""
    result = session.execute(
        update(Assignment).where(Assignment.status == "leased", Assignment.expires_at <= now)
        .values(status="expired")
    )
    session.commit()
    return result.rowcount or 0


def review_assignment(session: Session, assignment_id: str, decision: str) -> Assignment:
    """Approve or reject a submitted answer; a rejection frees the slot and drops the vote."""
    assignment = session.get(Assignment, assignment_id)
    if assignment is None:
        raise NotFound(f"assignment {assignment_id} not found")
    if assignment.status not in ("submitted", "approved", "rejected"):
        raise Conflict(f"assignment is {assignment.status}; only submitted answers can be reviewed")
    new_status = "approved" if decision == "approve" else "rejected"
    if new_status == assignment.status:
        session.commit()
        return assignment
    task = session.scalars(_for_update(select(Task).where(Task.id == assignment.task_id), session)).one()
    if new_status == "rejected":
        task.answers_count -= 1
        if task.status == "complete" and task.answers_count < task.required_answers:
            task.status = "open"
    elif assignment.status == "rejected":
        task.answers_count += 1
        if task.answers_count >= task.required_answers and task.status == "open":
            task.status = "complete"
    assignment.status = new_status
    session.commit()
    return assignment
