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
from sqlalchemy import and_, bindparam, exists, func, or_, select, update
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
_t, _a, _w, _p = TASKS.c, ASSIGNMENTS.c, WORKERS.c, PROJECTS.c

# Statements built once: building and cache-keying a statement costs as much as running it.
_PROJECT_FOR_LEASE = select(_p.kind, _p.lease_seconds, _p.status, _p.config).where(_p.id == bindparam("pid"))
_PROJECT_FOR_ANSWER = select(_p.kind, _p.adaptive).where(_p.id == bindparam("pid"))
_WORKER = select(_w.id, _w.blocked, _w.flagged).where(_w.source == bindparam("source"),
                                                       _w.external_id == bindparam("external_id"))
_HELD_LEASE = (
    select(_a.id, _a.task_id, _a.expires_at, _t.payload, _t.external_id).join(TASKS, _t.id == _a.task_id)
    .where(_a.project_id == bindparam("pid"), _a.worker_id == bindparam("wid"), _a.status == "leased",
           _a.expires_at > bindparam("now", type_=_a.expires_at.type))
    .order_by(_a.leased_at).limit(1)
)
_NEW_TOKEN = update(ASSIGNMENTS).where(_a.id == bindparam("aid")).values(submit_token_hash=bindparam("token_hash"))
_ASSIGNMENT_FOR_ANSWER = (
    select(_a.id, _a.status, _a.submit_token_hash, _a.task_id, _a.worker_id, _a.project_id, _a.leased_at,
           _a.expires_at, _w.blocked, _w.flagged)
    .join(WORKERS, _w.id == _a.worker_id).where(_a.id == bindparam("aid"))
)
_TASK_FOR_ANSWER = select(_t.id, _t.payload, _t.status, _t.required_answers, _t.answers_count,
                          _t.is_gold).where(_t.id == bindparam("tid"))
_MARK_SUBMITTED = update(ASSIGNMENTS).where(_a.id == bindparam("aid")).values(
    status="submitted", submitted_at=bindparam("now", type_=_a.submitted_at.type))
_COUNT_ANSWER = update(TASKS).where(_t.id == bindparam("tid")).values(
    answers_count=bindparam("count"), status=bindparam("new_status"), required_answers=bindparam("required"))


def _candidates(orders_key: str, with_skip: bool):
    """The lease's candidate query for one ordering; built once per ordering (and skip variant)."""
    key = (orders_key, with_skip)
    stmt = _CANDIDATE_QUERIES.get(key)
    if stmt is None:
        now = bindparam("now", type_=_a.expires_at.type)
        active = (select(func.count()).select_from(ASSIGNMENTS)
                  .where(_a.task_id == _t.id, _a.status == "leased", _a.expires_at > now)
                  .correlate(TASKS).scalar_subquery())
        mine = exists().where(_a.task_id == _t.id, _a.worker_id == bindparam("wid"))
        orders = {"gold_first": [_t.is_gold.desc()], "gold_last": [_t.is_gold.asc()], "plain": []}[orders_key]
        stmt = (select(_t.id, _t.required_answers, _t.payload, _t.external_id)
                .where(_t.project_id == bindparam("pid"), _t.status == "open", ~mine,
                       _t.answers_count + active < _t.required_answers)
                .order_by(*orders, _t.answers_count.desc(), _t.id)
                .limit(CANDIDATES_PER_ROUND))
        if with_skip:
            stmt = stmt.where(_t.id.not_in(bindparam("skip", expanding=True)))
        _CANDIDATE_QUERIES[key] = stmt
    return stmt


_CANDIDATE_QUERIES: dict = {}


def _candidate_params(project_id: int, worker_id: int, now: datetime, skip: set[int]) -> dict:
    params = {"pid": project_id, "wid": worker_id, "now": now}
    if skip:
        params["skip"] = sorted(skip)
    return params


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
    params = {"source": source, "external_id": external_id}
    found = conn.execute(_WORKER, params).first()
    if found is not None:  # the common case: one indexed read, no write
        return found
    insert = pg_insert if _is_postgres(session) else sqlite_insert
    conn.execute(
        insert(WORKERS)
        .values(source=source, external_id=external_id, blocked=False, flagged=False, skill={}, created_at=now)
        .on_conflict_do_nothing(index_elements=["source", "external_id"])
    )
    return conn.execute(_WORKER, params).one()


def used_slots(session: Session, task_id: int, now: datetime, exclude_assignment: str | None = None) -> int:
    """Active leases plus counted answers of a task, read fresh (never from the identity map)."""
    a = ASSIGNMENTS.c
    cond = [a.task_id == task_id, or_(a.status.in_(COUNTED), and_(a.status == "leased", a.expires_at > now))]
    if exclude_assignment is not None:
        cond.append(a.id != exclude_assignment)
    return session.connection().execute(select(func.count()).select_from(ASSIGNMENTS).where(*cond)).scalar() or 0


def lease_next(session: Session, project_id: int, source: str, external_id: str, now: datetime,
               rng: random.Random | None = None) -> Lease | None:
    """Lease the next task of a project to a worker, or None when nothing is left for them."""
    conn = session.connection()
    project = conn.execute(_PROJECT_FOR_LEASE, {"pid": project_id}).first()
    if project is None:
        raise NotFound(f"project {project_id} not found")
    worker = _worker_row(session, source, external_id, now)
    if worker.blocked:
        session.commit()
        raise Forbidden(f"worker {external_id!r} is blocked from this service")
    if project.status != "active":
        session.commit()
        return None

    # A worker who reloads the page resumes the lease they hold instead of taking a second slot.
    held = conn.execute(_HELD_LEASE, {"pid": project_id, "wid": worker.id, "now": now}).first()
    if held is not None:
        token = new_submit_token()
        conn.execute(_NEW_TOKEN, {"aid": held.id, "token_hash": hash_token(token)})
        session.commit()
        return Lease(held.id, token, held.expires_at, held.task_id, project.kind, held.payload, project_id,
                     held.external_id)

    gold_rate = float((project.config or {}).get("gold_rate", 0) or 0)
    prefer_gold = gold_rate > 0 and (rng or random).random() < gold_rate
    orders_key = "gold_first" if prefer_gold else "gold_last" if gold_rate > 0 else "plain"
    # On SQLite the whole lease runs alone (BEGIN IMMEDIATE): the candidate query is already exact. On
    # PostgreSQL the locked rows are counted again with a fresh snapshot.
    recount = _is_postgres(session)

    skip: set[int] = set()
    for attempt in range(MAX_LEASE_ROUNDS):
        rows = conn.execute(_for_update(_candidates(orders_key, bool(skip)), session, skip_locked=True),
                            _candidate_params(project_id, worker.id, now, skip)).all()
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
        if session.connection().execute(_candidates(orders_key, bool(skip)).limit(1),
                                        _candidate_params(project_id, worker.id, now, skip)).first() is None:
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
    row = conn.execute(_ASSIGNMENT_FOR_ANSWER, {"aid": assignment_id}).first()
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

    task = conn.execute(_for_update(_TASK_FOR_ANSWER, session), {"tid": row.task_id}).one()
    project = conn.execute(_PROJECT_FOR_ANSWER, {"pid": row.project_id}).one()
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
    conn.execute(_MARK_SUBMITTED, {"aid": row.id, "now": now})
    if flagged_fast and not row.flagged:
        conn.execute(update(WORKERS).where(w.id == row.worker_id).values(
            flagged=True, flag_reason=f"answered in {active_ms} ms (minimum {min_seconds_on_task:g} s)"))
    from app.services import gold, redundancy  # late import: both depend on consolidation

    answers_count = task.answers_count + 1
    status, required = redundancy.next_state(session, row.project_id, task.id, answers_count,
                                             task.required_answers, bool(project.adaptive))
    conn.execute(_COUNT_ANSWER, {"tid": task.id, "count": answers_count, "new_status": status,
                                 "required": required})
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
