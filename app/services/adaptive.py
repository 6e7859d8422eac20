"""Adaptive redundancy: ask the online crowd model whether a task still needs votes.

Binary kinds: worker records come from an OnlineBinary fitted on the project's counted votes. The fit
is cached per process and refreshed as the project grows (every 10 % more votes): a stale cache only
makes a task ask for a vote more or less, it can never break the leasing invariant.

Keypoints: a person is finished when every part's risk under a PartClicks fit is at most `min_risk`.
The fit uses that person's answers only (a few rows, milliseconds), so workers' records come from
the model's priors; the project-wide consolidation still learns them.
"""
from __future__ import annotations

import math
import threading

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

import consolidation as cons
from annotation_tasks import get_kind
from app.models import Answer, Assignment, Project, Task, Worker
from app.services.consolidate import counted_votes, label_column
from app.statuses import counts_as_vote

# project id -> (votes seen, last answer id seen, fitted model, worker code of each worker name)
_cache: dict[int, tuple[int, int, cons.OnlineBinary, dict[str, int]]] = {}
_lock = threading.Lock()
REFIT_GROWTH = 1.10


def _model(session: Session, project: Project) -> tuple[cons.OnlineBinary, dict[str, int]]:
    """The project's crowd model, fitted on worker codes, and the code of each worker name."""
    with _lock:
        cached = _cache.get(project.id)
    if cached is not None:
        seen, last_id, model, code_of = cached
        # Only the answers since the last fit are counted (index on project_id, id): this runs on every
        # answer of an adaptive project, so it must not scan the project.
        new = session.scalar(select(func.count()).select_from(Answer)
                             .where(Answer.project_id == project.id, Answer.id > last_id)) or 0
        if seen + new <= seen * REFIT_GROWTH + 20:
            return model, code_of
    policy = project.adaptive or {}
    model = cons.OnlineBinary(min_risk=policy.get("min_risk", 0.02), min_votes=policy.get("min_votes", 2),
                              max_votes=policy.get("max_votes", 5))
    last_id = session.scalar(select(func.max(Answer.id)).where(Answer.project_id == project.id)) or 0
    votes = counted_votes(session, project.id, {"label": label_column(project.kind)})
    if len(votes):
        model.fit(votes.task_ids, votes.worker_codes, votes["label"])
    code_of = {name: code for code, name in enumerate(votes.worker_names)}
    with _lock:
        _cache[project.id] = (len(votes), last_id, model, code_of)
    return model, code_of


def task_risk(session: Session, project: Project, task: Task) -> tuple[float, float, int]:
    """(P(label = 1), risk, votes) of one task under the project's current crowd model."""
    rows = _counted_task_answers(session, task)
    extract = label_column(project.kind)
    model, code_of = _model(session, project)
    # A worker the fit has not seen keeps their name: no code, so the model's pooled prior.
    prob, risk = model.task_posterior([code_of.get(w, w) for w, _ in rows], [extract(a) for _, a in rows])
    return prob, risk, len(rows)


def _counted_task_answers(session: Session, task: Task) -> list[tuple[str, dict]]:
    """("source:worker", answer) of the task's answers that count (not rejected, worker not blocked)."""
    rows = session.execute(
        select(Worker.source, Worker.external_id, Answer.answer)
        .join(Worker, Worker.id == Answer.worker_id)
        .join(Assignment, Assignment.id == Answer.assignment_id)
        .where(Answer.task_id == task.id, counts_as_vote(Assignment.status, Worker.blocked))
        .order_by(Answer.id)
    ).all()
    return [(f"{s}:{e}", a) for s, e, a in rows]


def keypoints_risk(session: Session, project: Project, task: Task) -> tuple[list[float], int]:
    """(risk per part, votes) of one keypoints task, from a PartClicks fit on its own answers."""
    rows = _counted_task_answers(session, task)
    if not rows:
        return [], 0
    policy = project.adaptive or {}
    payload = task.payload
    image = payload["image"]
    bbox = payload["bbox"]
    n = len(rows)
    model = cons.PartClicks(min_risk=float(policy.get("min_risk", 0.02))).fit(
        [task.id] * n, [w for w, _ in rows], np.array([np.asarray(a["keypoints"], dtype=float) for _, a in rows]),
        image_sizes=[[image["width"], image["height"]]] * n, scales=[math.sqrt(bbox[2] * bbox[3])] * n)
    return [float(r) for r in model.risk_[0]], n


def needs_more_votes(session: Session, project: Project, task: Task) -> bool:
    policy = project.adaptive or {}
    if project.kind == "keypoints":
        risk, n = keypoints_risk(session, project, task)
        if n >= int(policy.get("max_votes", 5)):
            return False
        return not (n >= int(policy.get("min_votes", 2)) and max(risk) <= float(policy.get("min_risk", 0.02)))
    if not get_kind(project.kind).single_label:
        return False
    _, risk, n = task_risk(session, project, task)
    max_votes = int(policy.get("max_votes", 5))
    if n >= max_votes:
        return False
    return not (n >= int(policy.get("min_votes", 2)) and risk <= float(policy.get("min_risk", 0.02)))
