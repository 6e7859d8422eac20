"""Adaptive redundancy: ask the online crowd model whether a task still needs votes.

Worker records come from an OnlineBinary fitted on the project's counted votes. The fit is cached per
process and refreshed as the project grows (every 10 % more votes): a stale cache only makes a task ask
for a vote more or less, it can never break the leasing invariant.
"""
from __future__ import annotations

import threading

from sqlalchemy import func, select
from sqlalchemy.orm import Session

import consolidation as cons
from app.models import Answer, Assignment, Project, Task, Worker
from app.services.consolidate import LABEL_OF, counted_votes

_cache: dict[int, tuple[int, cons.OnlineBinary]] = {}
_lock = threading.Lock()
REFIT_GROWTH = 1.10


def _model(session: Session, project: Project) -> cons.OnlineBinary:
    policy = project.adaptive or {}
    n_votes = session.scalar(select(func.count()).select_from(Answer).where(Answer.project_id == project.id)) or 0
    with _lock:
        cached = _cache.get(project.id)
    if cached is not None and n_votes <= cached[0] * REFIT_GROWTH + 20:
        return cached[1]
    model = cons.OnlineBinary(min_risk=policy.get("min_risk", 0.02), min_votes=policy.get("min_votes", 2),
                              max_votes=policy.get("max_votes", 5))
    votes = counted_votes(session, project.id)
    if votes.task_ids:
        extract = LABEL_OF[project.kind]
        model.fit(votes.task_ids, votes.workers, [extract(a) for a in votes.answers])
    with _lock:
        _cache[project.id] = (n_votes, model)
    return model


def task_risk(session: Session, project: Project, task: Task) -> tuple[float, float, int]:
    """(P(label = 1), risk, votes) of one task under the project's current crowd model."""
    rows = session.execute(
        select(Worker.source, Worker.external_id, Answer.answer)
        .join(Worker, Worker.id == Answer.worker_id)
        .join(Assignment, Assignment.id == Answer.assignment_id)
        .where(Answer.task_id == task.id, Assignment.status.in_(("submitted", "approved")),
               Worker.blocked.is_(False))
    ).all()
    extract = LABEL_OF[project.kind]
    model = _model(session, project)
    prob, risk = model.task_posterior([f"{s}:{e}" for s, e, _ in rows], [extract(a) for _, _, a in rows])
    return prob, risk, len(rows)


def needs_more_votes(session: Session, project: Project, task: Task) -> bool:
    if project.kind not in LABEL_OF:
        return False
    policy = project.adaptive or {}
    _, risk, n = task_risk(session, project, task)
    max_votes = int(policy.get("max_votes", 5))
    if n >= max_votes:
        return False
    return not (n >= int(policy.get("min_votes", 2)) and risk <= float(policy.get("min_risk", 0.02)))
