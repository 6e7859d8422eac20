"""Adaptive redundancy: ask the online crowd model whether a task still needs votes.

Binary kinds: worker records come from an OnlineBinary fitted on the project's counted votes. The fit
is cached per process and refreshed as the project grows (every 10 % more votes): a stale cache only
makes a task ask for a vote more or less, it can never break the leasing invariant.

Keypoints: a person is finished when every part's risk under a PartClicks fit is at most `min_risk`.
The fit uses that person's answers only (a few rows, milliseconds), so workers' records come from
the model's priors; the project-wide consolidation still learns them.

Machine votes (app/services/predictions.py) enter the binary model as the votes of machine workers,
one per predictor and score bin (consolidation.machine): their records are learned from the people's
votes, they never count towards `min_votes`/`max_votes` (people's votes), and each task's risk, the
machine vote included, is written to `tasks.risk` for the "risk_first" lease order.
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
from app.services.predictions import machine_votes
from app.statuses import TaskStatus, counts_as_vote
from consolidation.machine import MACHINE_PREFIX, MachineWorker

# (database, project id) -> (votes seen, last answer id seen, fitted model, worker code of each worker name).
# The database is in the key: a process (a job runner, a test) may serve more than one.
_cache: dict[tuple[str, int], tuple[int, int, cons.OnlineBinary, dict[str, int]]] = {}
_lock = threading.Lock()
REFIT_GROWTH = 1.10


def _model(session: Session, project: Project) -> tuple[cons.OnlineBinary, dict[str, int]]:
    """The project's crowd model, fitted on worker codes, and the code of each worker name."""
    key = _cache_key(session, project.id)
    with _lock:
        cached = _cache.get(key)
    if cached is not None:
        seen, last_id, model, code_of = cached
        # Only the answers since the last fit are counted (index on project_id, id): this runs on every
        # answer of an adaptive project, so it must not scan the project.
        new = session.scalar(select(func.count()).select_from(Answer)
                             .where(Answer.project_id == project.id, Answer.id > last_id)) or 0
        if seen + new <= seen * REFIT_GROWTH + 20:
            return model, code_of
    policy = project.adaptive or {}
    last_id = session.scalar(select(func.max(Answer.id)).where(Answer.project_id == project.id)) or 0
    extract = label_column(project.kind)
    votes = counted_votes(session, project.id, {"label": extract})
    code_of: dict[str, int] = {name: code for code, name in enumerate(votes.worker_names)}
    voted = set(np.asarray(votes.task_ids).tolist()) if len(votes) else set()
    mt, mw, ml = [], [], []
    for task_id, predictor, answer, score in machine_votes(session, project.id):
        name = machine_name(predictor, score)
        code = code_of.setdefault(name, len(code_of))
        if task_id in voted:  # a task with no person's vote teaches nothing about the machine
            mt.append(task_id)
            mw.append(code)
            ml.append(extract(answer))
    machine_codes = [code for name, code in code_of.items() if name.startswith(MACHINE_PREFIX)]
    model = cons.OnlineBinary(min_risk=policy.get("min_risk", 0.02), min_votes=policy.get("min_votes", 2),
                              max_votes=policy.get("max_votes", 5), machine_workers=machine_codes)
    if len(votes):
        model.fit(np.concatenate([np.asarray(votes.task_ids), np.asarray(mt, dtype=np.int64)]),
                  np.concatenate([np.asarray(votes.worker_codes), np.asarray(mw, dtype=np.int64)]),
                  np.concatenate([np.asarray(votes["label"]), np.asarray(ml, dtype=np.int64)]))
    with _lock:
        _cache[key] = (len(votes), last_id, model, code_of)
    return model, code_of


def _cache_key(session: Session, project_id: int) -> tuple[str, int]:
    return session.get_bind().engine.url.render_as_string(hide_password=True), project_id


def warm(session: Session, project: Project) -> None:
    """Fit (or refresh) the project's model in this process's cache, e.g. on a read-only session before
    the refit job's short write (app/services/refits.py)."""
    if get_kind(project.kind).single_label:
        _model(session, project)


def machine_name(predictor: str, score: float | None) -> str:
    """The model's worker of a machine vote: one per predictor and score bin."""
    return MachineWorker(name=predictor).worker_of(score)


def forget(project_id: int) -> None:
    """Drop the cached fit (new machine votes: the records must be learned again), in every database."""
    with _lock:
        for key in [key for key in _cache if key[1] == project_id]:
            del _cache[key]


def task_risk(session: Session, project: Project, task: Task) -> tuple[float, float, int]:
    """(P(label = 1), risk, votes) of one task under the project's current crowd model."""
    rows = _counted_task_answers(session, task)
    extract = label_column(project.kind)
    model, code_of = _model(session, project)
    machine = [(machine_name(p, score), a) for _, p, a, score in machine_votes(session, project.id, task.id)]
    # A worker the fit has not seen keeps their name: no code, so the model's pooled prior (a machine
    # worker the fit has not seen: no information).
    prob, risk = model.task_posterior([code_of.get(w, w) for w, _ in rows + machine],
                                      [extract(a) for _, a in rows + machine])
    return prob, risk, len(rows)


def refresh_risks(session: Session, project: Project) -> int:
    """Write `tasks.risk` of every open task of a binary project (after an upload of machine votes);
    returns how many were scored. Refits the model first."""
    if not get_kind(project.kind).single_label:
        return 0
    forget(project.id)
    n = 0
    for task in session.scalars(select(Task).where(Task.project_id == project.id, Task.status == TaskStatus.OPEN)):
        task.risk = task_risk(session, project, task)[1]
        n += 1
    session.flush()
    return n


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
    if get_kind(project.kind).risk_per_part:
        risk, n = keypoints_risk(session, project, task)
        task.risk = max(risk) if risk else None
        if n >= int(policy.get("max_votes", 5)):
            return False
        return not (n >= int(policy.get("min_votes", 2)) and max(risk) <= float(policy.get("min_risk", 0.02)))
    if not get_kind(project.kind).single_label:
        return False
    _, risk, n = task_risk(session, project, task)
    task.risk = risk  # for the "risk_first" lease order
    max_votes = int(policy.get("max_votes", 5))
    if n >= max_votes:
        return False
    return not (n >= int(policy.get("min_votes", 2)) and risk <= float(policy.get("min_risk", 0.02)))
