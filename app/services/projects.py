"""Projects and their tasks: creation, bulk import, progress and read-outs."""
from __future__ import annotations

import statistics
from datetime import datetime
from typing import Any, Iterator

from pydantic import ValidationError
from sqlalchemy import case, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from annotation_tasks import KINDS, get_kind
from app.db import keyset_batches
from app.models import Answer, Assignment, GoldAnswer, Project, Task, Worker
from app.services.errors import Conflict, Invalid, NotFound
from app.statuses import AssignmentStatus, TaskStatus, fills_a_slot
from app.worker_core.answering import validate_answer


def create_project(session: Session, *, name: str, kind: str, redundancy: int, lease_seconds: int,
                   adaptive: dict | None, instructions: str | None, config: dict, now: datetime,
                   build_id: int | None = None, stage: str | None = None, commit: bool = True,
                   identity: str | None = None) -> Project:
    """`identity` None: a build's later stage takes its earlier stages' mode (the same crowd goes on), else
    the app's `default_identity` (carried by its sessions), else `invite`."""
    if kind not in KINDS:
        raise Invalid([{"loc": ["body", "kind"], "msg": f"unknown task kind {kind!r}; known: "
                        f"{', '.join(sorted(KINDS))}", "type": "value_error"}])
    project = Project(
        name=name, kind=kind, redundancy=redundancy, lease_seconds=lease_seconds, adaptive=adaptive,
        instructions=instructions if instructions is not None else get_kind(kind).instructions,
        config=config, status="active", build_id=build_id, stage=stage, created_at=now,
        identity=identity or _stage_identity(session, build_id) or session.info.get("default_identity") or "invite",
    )
    session.add(project)
    session.flush()
    if commit:
        session.commit()
    return project


def _stage_identity(session: Session, build_id: int | None) -> str | None:
    if build_id is None:
        return None
    return session.scalars(select(Project.identity).where(Project.build_id == build_id).order_by(Project.id)).first()


def get_project(session: Session, project_id: int) -> Project:
    project = session.get(Project, project_id)
    if project is None:
        raise NotFound(f"project {project_id} not found")
    return project


def initial_requirement(project: Project) -> int:
    if project.adaptive:
        return int(project.adaptive.get("min_votes", 2))
    return project.redundancy


def add_tasks(session: Session, project: Project, items: list[dict[str, Any]], now: datetime,
              commit: bool = True) -> list[int]:
    """All or nothing: every payload (and gold answer) is validated before any row is written."""
    kind = get_kind(project.kind)
    errors: list[dict] = []
    parsed: list[tuple[str | None, dict, dict | None]] = []
    seen_external: dict[str, int] = {}
    for index, item in enumerate(items):
        external_id = item.get("external_id")
        try:
            payload = kind.parse_payload(item.get("payload")).model_dump(mode="json")
        except ValidationError as exc:
            for err in exc.errors(include_url=False, include_context=False, include_input=False):
                errors.append({"loc": ["body", "tasks", index, "payload", *err["loc"]], "msg": err["msg"],
                               "type": err["type"]})
            continue
        gold = None
        if item.get("gold") is not None:
            try:
                gold = validate_answer(project.kind, payload, item["gold"])
            except Invalid as exc:
                for err in exc.detail:
                    loc = ["body", "tasks", index, "gold", *err["loc"][2:]]
                    errors.append({**err, "loc": loc})
                continue
        if external_id is not None:
            if external_id in seen_external:
                errors.append({"loc": ["body", "tasks", index, "external_id"],
                               "msg": f"external_id {external_id!r} repeats task {seen_external[external_id]}",
                               "type": "value_error"})
                continue
            seen_external[external_id] = index
        parsed.append((external_id, payload, gold))
    if not errors and seen_external:
        taken = session.scalars(select(Task.external_id).where(
            Task.project_id == project.id, Task.external_id.in_(list(seen_external)))).all()
        for ext in taken:
            errors.append({"loc": ["body", "tasks", seen_external[ext], "external_id"],
                           "msg": f"a task with external_id {ext!r} already exists in this project",
                           "type": "value_error"})
    if errors:
        session.rollback()
        raise Invalid(errors[:100])
    required = initial_requirement(project)
    tasks = [Task(project_id=project.id, external_id=ext, payload=payload, status="open",
                  required_answers=required, answers_count=0, is_gold=gold is not None, created_at=now)
             for ext, payload, gold in parsed]
    session.add_all(tasks)
    try:
        session.flush()
    except IntegrityError:
        session.rollback()
        raise Conflict("a task with one of these external ids was created concurrently") from None
    for task, (_, _, gold) in zip(tasks, parsed):
        if gold is not None:
            session.add(GoldAnswer(task_id=task.id, answer=gold, created_at=now))
    ids = [t.id for t in tasks]
    if commit:
        session.commit()
    return ids


def set_gold(session: Session, project: Project, task_id: int, answer: Any, now: datetime) -> dict:
    task = session.get(Task, task_id)
    if task is None or task.project_id != project.id:
        raise NotFound(f"task {task_id} not found in project {project.id}")
    stored = validate_answer(project.kind, task.payload, answer)
    gold = session.get(GoldAnswer, task_id)
    if gold is None:
        session.add(GoldAnswer(task_id=task_id, answer=stored, created_at=now))
    else:
        gold.answer = stored
    task.is_gold = True
    session.commit()
    return stored


def remove_gold(session: Session, project: Project, task_id: int) -> bool:
    """The task stops being gold (its answers count again as any task's, and no longer test workers);
    True if it was gold."""
    task = session.get(Task, task_id)
    if task is None or task.project_id != project.id:
        raise NotFound(f"task {task_id} not found in project {project.id}")
    gold = session.get(GoldAnswer, task_id)
    if gold is not None:
        session.delete(gold)
    was_gold = task.is_gold or gold is not None
    task.is_gold = False
    session.commit()
    return was_gold


def list_tasks(session: Session, project: Project, status: str | None, limit: int, cursor: int | None):
    stmt = select(Task).where(Task.project_id == project.id).order_by(Task.id).limit(limit + 1)
    if status:
        stmt = stmt.where(Task.status == status)
    if cursor is not None:
        stmt = stmt.where(Task.id > cursor)
    rows = list(session.scalars(stmt))
    next_cursor = rows[limit - 1].id if len(rows) > limit else None
    return rows[:limit], next_cursor


def progress(session: Session, project: Project, now: datetime) -> dict[str, int]:
    tasks_total, tasks_complete = session.execute(
        select(func.count(), func.coalesce(func.sum(case((Task.status == TaskStatus.COMPLETE, 1), else_=0)), 0))
        .where(Task.project_id == project.id)
    ).one()
    answers = session.scalar(select(func.count()).select_from(Answer).join(Assignment).where(
        Answer.project_id == project.id, fills_a_slot(Assignment.status)))
    leases = session.scalar(select(func.count()).select_from(Assignment).where(
        Assignment.project_id == project.id, Assignment.status == AssignmentStatus.LEASED, Assignment.expires_at > now))
    workers = session.scalar(select(func.count(func.distinct(Answer.worker_id))).where(
        Answer.project_id == project.id))
    return {"tasks_total": int(tasks_total), "tasks_complete": int(tasks_complete),
            "answers_submitted": int(answers or 0), "leases_active": int(leases or 0),
            "workers": int(workers or 0)}


def iter_answer_records(session: Session, project_id: int, batch: int = 1000) -> Iterator[dict[str, Any]]:
    """Every submitted answer of a project with its task and worker, in answer order, in batches.

    Plain columns, not ORM objects: the identity map stays empty however many answers stream by."""
    query = (select(Answer.id, Answer.project_id, Answer.task_id, Task.external_id, Worker.external_id, Worker.source,
                    Answer.answer, Answer.started_at, Answer.submitted_at, Answer.active_ms, Answer.assignment_id,
                    Assignment.status, Answer.flagged_fast)
             .join(Task, Task.id == Answer.task_id)
             .join(Worker, Worker.id == Answer.worker_id)
             .join(Assignment, Assignment.id == Answer.assignment_id)
             .where(Answer.project_id == project_id))
    for rows in keyset_batches(session, query, Answer.id, batch):
        for (answer_id, pid, task_id, task_ext, w_ext, w_source, answer, started, submitted, active_ms, assignment_id,
             status, flagged_fast) in rows:
            yield {
                "answer_id": answer_id, "project_id": pid, "task_id": task_id, "task_external_id": task_ext,
                "worker_id": w_ext, "worker_source": w_source, "answer": answer,
                "started_at": started.isoformat(), "submitted_at": submitted.isoformat(), "active_ms": active_ms,
                "assignment_id": assignment_id, "status": status, "flagged_fast": flagged_fast,
            }


def answers_agree(kind_name: str, answer: dict, gold: dict) -> bool:
    return get_kind(kind_name).agrees(answer, gold)


def worker_stats(session: Session, project: Project) -> list[dict[str, Any]]:
    """Each answering worker's counts, median time and gold accuracy. Plain columns, and an answer's JSON
    only where its task is gold: the console's workers tab reads this for every answer of the project."""
    answered = select(Answer.worker_id).where(Answer.project_id == project.id).distinct()
    stats: dict[int, dict[str, Any]] = {}
    key = str(project.id)
    for wid, external_id, source, blocked, flagged, flag_reason, person_id, skill in session.execute(
            select(Worker.id, Worker.external_id, Worker.source, Worker.blocked, Worker.flagged, Worker.flag_reason,
                   Worker.person_id, Worker.skill).where(Worker.id.in_(answered)).order_by(Worker.id)):
        stats[wid] = {"worker_id": external_id, "source": source, "id": wid, "answers": 0, "rejected": 0,
                      "gold_answers": 0, "gold_correct": 0, "blocked": blocked, "flagged": flagged,
                      "flag_reason": flag_reason, "person_id": person_id, "skill": (skill or {}).get(key)}
    times: dict[int, list[float]] = {wid: [] for wid in stats}
    rejected = AssignmentStatus.REJECTED
    for wid, active_ms, started, submitted, status in session.execute(
            select(Answer.worker_id, Answer.active_ms, Answer.started_at, Answer.submitted_at, Assignment.status)
            .join(Assignment, Assignment.id == Answer.assignment_id).where(Answer.project_id == project.id)):
        s = stats[wid]
        s["answers"] += 1
        s["rejected"] += status == rejected
        times[wid].append(active_ms / 1000 if active_ms is not None else (submitted - started).total_seconds())
    for wid, answer, gold in session.execute(
            select(Answer.worker_id, Answer.answer, GoldAnswer.answer)
            .join(GoldAnswer, GoldAnswer.task_id == Answer.task_id).where(Answer.project_id == project.id)):
        stats[wid]["gold_answers"] += 1
        stats[wid]["gold_correct"] += answers_agree(project.kind, answer, gold)
    out = []
    for wid, s in stats.items():
        s["median_seconds"] = statistics.median(times[wid])
        s["gold_accuracy"] = s["gold_correct"] / s["gold_answers"] if s["gold_answers"] else None
        out.append(s)
    return out


def set_worker_blocked(session: Session, worker_id: int, blocked: bool, reason: str | None = None) -> Worker:
    """Block or unblock a worker and every identity linked to it (app/services/persons.py)."""
    from app.services import persons

    return persons.set_blocked(session, worker_id, blocked, reason)
