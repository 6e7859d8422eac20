"""The practice round on the server: each worker's first answer to each item is stored and scored here, an
item's expected answer is given only once the worker answered it, and the lease refuses real tasks to a
worker below the project's threshold (the rules: app/worker_core/practice.py)."""
from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.models import PracticeAnswer, Project, Worker, WorkerSession
from app.services import errors
from app.services.projects import answers_agree
from app.worker_core import answering
from app.worker_core import practice as rules


def worker_session(session: Session, credential_hashes: tuple[str, ...], project_id: int) -> WorkerSession:
    """The project's worker session the request presents (bearer token or page cookie); 401 without one."""
    if credential_hashes:
        found = session.scalars(select(WorkerSession).where(WorkerSession.token_hash.in_(credential_hashes),
                                                            WorkerSession.project_id == project_id)).first()
        if found is not None:
            return found
    raise errors.Unauthorized("open the task page first (or a worker session): practice needs a worker session")


def _project(session: Session, project_id: int) -> Project:
    project = session.get(Project, project_id)
    if project is None:
        raise errors.NotFound(f"project {project_id} not found")
    return project


def _stored(session: Session, project_id: int, worker_id: int) -> dict[str, PracticeAnswer]:
    return {row.item_key: row for row in session.scalars(select(PracticeAnswer).where(
        PracticeAnswer.project_id == project_id, PracticeAnswer.worker_id == worker_id))}


def _feedback(kind: str, index: int, item: dict, row: PracticeAnswer) -> dict[str, Any]:
    """What a worker sees of an item they answered: their first answer, whether it was right, the expected
    answer and its explanation (practice items are not data: showing their answers is the point)."""
    return {"item": index, "answer": row.answer, "correct": row.correct,
            "expected": answering.validate_answer(kind, item["payload"], item["answer"]),
            "explanation": str(item.get("explanation") or "")[:2000]}


def _summary(config: dict, stored: dict[str, PracticeAnswer]) -> dict[str, Any]:
    items = rules.items(config)
    answered, right = rules.score(config, {k: r.correct for k, r in stored.items()})
    needed = rules.min_correct(config, len(items))
    return {"n_items": len(items), "answered_total": answered, "correct_total": right, "needed": needed,
            "complete": answered == len(items), "qualified": right >= needed}


def state(session: Session, project_id: int, held: WorkerSession) -> dict[str, Any]:
    """The worker's practice round so far: feedback on each item they answered (only those), and the score."""
    project = _project(session, project_id)
    config = project.config or {}
    stored = _stored(session, project_id, held.worker_id)
    answered = []
    for index, item in enumerate(rules.items(config)):
        row = stored.get(rules.item_key(item))
        if row is not None:
            answered.append(_feedback(project.kind, index, item, row))
    return {**_summary(config, stored), "answered": answered}


def answer(session: Session, project_id: int, held: WorkerSession, index: int, given: Any,
           now: datetime) -> dict[str, Any]:
    """Store the worker's answer to practice item `index` unless they answered it before (the first answer
    counts: `first` says whether this one did), and reply with its feedback and the score. A worker who
    answered every item and stayed below the threshold is flagged for review."""
    project = _project(session, project_id)
    config = project.config or {}
    items = rules.items(config)
    if not 0 <= index < len(items):
        raise errors.NotFound(f"practice item {index} not found (this project has {len(items)})")
    item, key = items[index], rules.item_key(items[index])
    stored = _stored(session, project_id, held.worker_id)
    first = key not in stored
    if first:
        kept = answering.validate_answer(project.kind, item["payload"], given)  # 422 before anything is stored
        expected = answering.validate_answer(project.kind, item["payload"], item["answer"])
        row = PracticeAnswer(project_id=project_id, worker_id=held.worker_id, session_id=held.id, item_key=key,
                             item_index=index, answer=kept, correct=answers_agree(project.kind, kept, expected),
                             created_at=now)
        try:
            with session.begin_nested():
                session.add(row)
        except IntegrityError:  # the same item answered by a request in flight: that one was first
            first = False
            stored = _stored(session, project_id, held.worker_id)
        else:
            stored[key] = row
    summary = _summary(config, stored)
    if summary["complete"] and not summary["qualified"]:
        worker = session.get(Worker, held.worker_id)
        if worker is not None and not worker.flagged:
            worker.flagged = True
            worker.flag_reason = (f"practice round: {summary['correct_total']} of {summary['n_items']} right "
                                  f"(needed {summary['needed']})")
    reply = {**_feedback(project.kind, index, item, stored[key]), "first": first, **summary}
    session.commit()
    return reply
