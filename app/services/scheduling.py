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


def _for_update(stmt, session: Session, skip_locked: bool = False):
    if session.get_bind().dialect.name == "postgresql":
        return stmt.with_for_update(skip_locked=skip_locked)
    return stmt


def get_or_create_worker(session: Session, source: str, external_id: str, now: datetime) -> Worker:
    if not external_id or len(external_id) > 200:
        raise Invalid("worker_id must be 1 to 200 characters")
    dialect = session.get_bind().dialect.name
    insert = pg_insert if dialect == "postgresql" else sqlite_insert
    session.execute(
        insert(Worker)
        .values(source=source, external_id=external_id, blocked=False, flagged=False, skill={}, created_at=now)
        .on_conflict_do_nothing(index_elements=["source", "external_id"])
    )
    return session.scalars(
        select(Worker).where(Worker.source == source, Worker.external_id == external_id)
    ).one()


def used_slots(session: Session, task_id: int, now: datetime, exclude_assignment: str | None = None) -> int:
    """Active leases plus counted answers of a task, read fresh (never from the identity map)."""
    cond = [
        Assignment.task_id == task_id,
        or_(Assignment.status.in_(COUNTED), and_(Assignment.status == "leased", Assignment.expires_at > now)),
    ]
    if exclude_assignment is not None:
        cond.append(Assignment.id != exclude_assignment)
    return session.scalar(select(func.count()).select_from(Assignment).where(*cond)) or 0


def _active_leases_subquery(now: datetime):
    return (
        select(func.count())
        .select_from(Assignment)
        .where(Assignment.task_id == Task.id, Assignment.status == "leased", Assignment.expires_at > now)
        .correlate(Task)
        .scalar_subquery()
    )


def lease_next(session: Session, project_id: int, source: str, external_id: str, now: datetime,
               rng: random.Random | None = None) -> Lease | None:
    """Lease the next task of a project to a worker, or None when nothing is left for them."""
    project = session.get(Project, project_id)
    if project is None:
        raise NotFound(f"project {project_id} not found")
    worker = get_or_create_worker(session, source, external_id, now)
    if worker.blocked:
        raise Forbidden(f"worker {external_id!r} is blocked from this service")
    if project.status != "active":
        session.commit()
        return None

    # A worker who reloads the page resumes the lease they hold instead of taking a second slot.
    held = session.scalars(
        select(Assignment).where(
            Assignment.project_id == project_id, Assignment.worker_id == worker.id,
            Assignment.status == "leased", Assignment.expires_at > now,
        ).order_by(Assignment.leased_at).limit(1)
    ).first()
    if held is not None:
        token = new_submit_token()
        held.submit_token_hash = hash_token(token)
        task = session.get(Task, held.task_id)
        session.commit()
        return Lease(held.id, token, held.expires_at, task.id, project.kind, task.payload, project_id,
                     task.external_id)

    gold_rate = float((project.config or {}).get("gold_rate", 0) or 0)
    prefer_gold = gold_rate > 0 and (rng or random).random() < gold_rate
    orders = ([Task.is_gold.desc()] if prefer_gold else [Task.is_gold.asc()] if gold_rate > 0 else [])
    orders += [Task.answers_count.desc(), Task.id]

    skip: set[int] = set()
    for attempt in range(MAX_LEASE_ROUNDS):
        mine = exists().where(Assignment.task_id == Task.id, Assignment.worker_id == worker.id)
        stmt = (
            select(Task.id, Task.required_answers)
            .where(
                Task.project_id == project_id, Task.status == "open", ~mine,
                Task.answers_count + _active_leases_subquery(now) < Task.required_answers,
            )
            .order_by(*orders)
            .limit(CANDIDATES_PER_ROUND)
        )
        if skip:
            stmt = stmt.where(Task.id.not_in(skip))
        rows = session.execute(_for_update(stmt, session, skip_locked=True)).all()
        for task_id, required in rows:
            # The lock is held now: count again with a fresh snapshot.
            if used_slots(session, task_id, now) >= required:
                skip.add(task_id)
                continue
            token = new_submit_token()
            assignment = Assignment(
                id=new_assignment_id(), project_id=project_id, task_id=task_id, worker_id=worker.id,
                status="leased", submit_token_hash=hash_token(token), leased_at=now,
                expires_at=now + timedelta(seconds=project.lease_seconds),
            )
            # An expired or returned assignment of this worker on this task never comes back.
            session.add(assignment)
            try:
                session.flush()
            except IntegrityError:
                # The same worker leased this task from another request at the same moment.
                session.rollback()
                return lease_next(session, project_id, source, external_id, now, rng)
            task = session.get(Task, task_id)
            session.commit()
            return Lease(assignment.id, token, assignment.expires_at, task_id, project.kind, task.payload,
                         project_id, task.external_id)
        if len(rows) == CANDIDATES_PER_ROUND:
            continue  # every candidate of this round was full; look further
        # Nothing unlocked is left. Tasks locked by other leases in flight may still have a slot once those
        # commit: only answer "nothing left" when no eligible task exists at all.
        session.commit()
        if session.execute(stmt.limit(1)).first() is None:
            session.commit()
            return None
        session.commit()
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
    assignment = _load_assignment(session, assignment_id, submit_token)
    receipt = receipt_for(assignment.id, assignment.submit_token_hash)
    if assignment.status in ("submitted", "approved", "rejected"):
        stored = assignment.answer
        if stored is not None and client_submission_id and stored.client_submission_id == client_submission_id:
            session.commit()
            task = session.get(Task, assignment.task_id)
            return SubmitResult("submitted", receipt, task.status == "complete", duplicate=True,
                                project_id=assignment.project_id)
        raise Conflict("this assignment was already answered")
    if assignment.status == "returned":
        raise Conflict("this assignment was returned; lease a new task")
    worker = session.get(Worker, assignment.worker_id)
    if worker.blocked:
        raise Forbidden("this worker is blocked from this service")

    task = session.scalars(_for_update(select(Task).where(Task.id == assignment.task_id), session)).one()
    project = session.get(Project, assignment.project_id)
    stored_answer = validate_answer(project.kind, task.payload, answer)

    if assignment.status == "expired" or assignment.expires_at <= now:
        # A late answer keeps its slot only if nobody took the slot meanwhile.
        if task.status != "open" or used_slots(session, task.id, now, exclude_assignment=assignment.id) \
                + 1 > task.required_answers:
            assignment.status = "expired"
            session.commit()
            raise Conflict("the lease expired and its slot was given to another worker")

    flagged_fast = bool(min_seconds_on_task and active_ms is not None and active_ms < min_seconds_on_task * 1000)
    session.add(Answer(
        assignment_id=assignment.id, project_id=assignment.project_id, task_id=task.id,
        worker_id=assignment.worker_id, answer=stored_answer, client_submission_id=client_submission_id,
        started_at=assignment.leased_at, submitted_at=now, active_ms=active_ms, flagged_fast=flagged_fast,
    ))
    assignment.status = "submitted"
    assignment.submitted_at = now
    task.answers_count += 1
    if flagged_fast and not worker.flagged:
        worker.flagged = True
        worker.flag_reason = f"answered in {active_ms} ms (minimum {min_seconds_on_task:g} s)"
    from app.services import gold, redundancy  # late import: both depend on consolidation

    redundancy.update_task_requirement(session, project, task)
    if task.is_gold:
        session.flush()
        gold.enforce_gold_threshold(session, project, worker)
    session.commit()
    return SubmitResult("submitted", receipt, task.status == "complete", project_id=assignment.project_id)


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
