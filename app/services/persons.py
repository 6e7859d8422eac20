"""People behind worker identities: an admin links the identities of one person (a Prolific id and an
invitation, ids the sybil signals group together), and from then on a block, `max_tasks_per_worker` and
one vote per task follow the person, not the identity.

A person is `workers.person_id`, the id of the group's lowest-numbered identity, set on every identity of
the group (NULL for an identity alone): a lease finds a person's other identities by an indexed lookup.
A block is written on every identity of the person when it is set (here, the one place), so every reader
of `workers.blocked` (leases, answers, pages, consolidation) follows the person with no read added.
"""
from __future__ import annotations

from typing import Iterable

from sqlalchemy import or_, select
from sqlalchemy.orm import Session

from app.models import Worker
from app.services.errors import Invalid, NotFound

MACHINE_SOURCE = "machine"  # app/services/predictions.py: a predictor is no person


def get_worker(session: Session, worker_id: int) -> Worker:
    worker = session.get(Worker, worker_id)
    if worker is None:
        raise NotFound(f"worker {worker_id} not found")
    return worker


def identities(session: Session, worker: Worker, *, lock: bool = False) -> list[Worker]:
    """Every identity of the worker's person (the worker alone when it is linked to nobody), by id."""
    if worker.person_id is None:
        return [worker]
    query = select(Worker).where(Worker.person_id == worker.person_id).order_by(Worker.id)
    return list(session.scalars(query.with_for_update() if lock else query))


def _members(session: Session, workers: Iterable[Worker]) -> list[Worker]:
    """The workers and every identity linked to any of them, each row locked (PostgreSQL) so that a
    concurrent link or block sees this one's outcome."""
    workers = list(workers)
    ids = {w.id for w in workers}
    persons = {w.person_id for w in workers if w.person_id is not None}
    condition = Worker.id.in_(sorted(ids))
    if persons:
        condition = or_(condition, Worker.person_id.in_(sorted(persons)))
    return list(session.scalars(select(Worker).where(condition).order_by(Worker.id).with_for_update()))


def block_person(session: Session, worker: Worker, reason: str | None) -> list[Worker]:
    """Block the worker and every identity linked to it (no commit: the caller's transaction)."""
    members = identities(session, worker, lock=True)
    for member in members:
        if not member.blocked:
            member.blocked = True
            member.blocked_reason = reason if member.id == worker.id else _linked_reason(worker, reason)
    return members


def _linked_reason(worker: Worker, reason: str | None) -> str:
    return f"linked to blocked worker {worker.id}" + (f": {reason}" if reason else "")


def set_blocked(session: Session, worker_id: int, blocked: bool, reason: str | None = None) -> Worker:
    """Block or unblock a worker and every identity of its person, committed."""
    worker = get_worker(session, worker_id)
    if blocked:
        block_person(session, worker, reason)
        worker.blocked_reason = reason  # the one blocked by name keeps the reason given, even if blocked before
    else:
        for member in identities(session, worker, lock=True):
            member.blocked, member.blocked_reason = False, None
    session.commit()
    return worker


def link(session: Session, worker_id: int, others: list[int]) -> list[Worker]:
    """Link identities as one person (merging the persons they already belong to), committed: every
    identity of it. If any of them is blocked, all of them are."""
    ids = sorted(set(others) - {worker_id})
    if not ids:
        raise Invalid([{"loc": ["body", "worker_ids"], "msg": "name at least one other worker to link",
                        "type": "value_error"}])
    workers = [get_worker(session, wid) for wid in [worker_id, *ids]]
    machines = [w.id for w in workers if w.source == MACHINE_SOURCE]
    if machines:
        raise Invalid([{"loc": ["body", "worker_ids"], "msg": f"worker(s) {machines} are predictors, not people",
                        "type": "value_error"}])
    members = _members(session, workers)
    person = min(m.id for m in members)
    for member in members:
        member.person_id = person
    blocked = next((m for m in members if m.blocked), None)
    if blocked is not None:
        for member in members:
            if not member.blocked:
                member.blocked, member.blocked_reason = True, _linked_reason(blocked, blocked.blocked_reason)
    session.commit()
    return members


def unlink(session: Session, worker_id: int) -> list[Worker]:
    """Take an identity out of its person, committed: the identities left of that person (a single
    one is alone again, and a person whose id was this identity's is renamed after the lowest left).
    Blocks stay as they are: unblock an identity by name."""
    worker = get_worker(session, worker_id)
    members = identities(session, worker, lock=True)
    worker.person_id = None
    rest = [m for m in members if m.id != worker.id]
    person = min((m.id for m in rest), default=None) if len(rest) > 1 else None
    for member in rest:
        member.person_id = person
    session.commit()
    return rest
