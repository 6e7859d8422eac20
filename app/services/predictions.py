"""Machine votes: a predictor's answers, uploaded by the admin, stored as a worker of source "machine".

A machine vote is not an Answer: it takes no assignment and no slot and never counts towards a task's
`answers_count`, so the leasing invariants do not see it. The online model of an adaptive project
(app/services/adaptive.py) reads it as the votes of one more worker whose record is learned from the
people's votes (consolidation.machine), never trusted by fiat. docs/machine-worker.md.
"""
from __future__ import annotations

import csv
import io
import json
import math
import re
from datetime import datetime
from typing import Any, Iterator

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.models import MachineVote, Project, Task, Worker
from app.services.errors import Invalid, ServiceError
from app.worker_core.answering import validate_answer

MACHINE_SOURCE = "machine"
PREDICTOR_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")
MAX_PREDICTIONS = 100_000


def _error(loc: list, msg: str) -> Invalid:
    return Invalid([{"loc": ["body", *loc], "msg": msg, "type": "value_error"}])


def parse_predictions(data: str, fmt: str) -> list[dict[str, Any]]:
    """Rows `{"task": external id or task id, "answer": dict, "score": float or None}` of an upload.

    JSONL: one object a line with `task` (the task's external id; or `task_id`), `answer` (as a worker
    would send it) and optional `score` (the predictor's confidence, 0..1). CSV: columns `task`,
    `answer` (the answer as JSON) and optional `score`."""
    rows: list[dict[str, Any]] = []
    if fmt == "jsonl":
        for n, line in enumerate(data.splitlines(), start=1):
            if not line.strip():
                continue
            try:
                item = json.loads(line)
            except json.JSONDecodeError as exc:
                raise _error(["data", n], f"line {n} is not JSON: {exc.msg}") from None
            if not isinstance(item, dict):
                raise _error(["data", n], f"line {n} must be a JSON object")
            rows.append(_row(item, n))
    elif fmt == "csv":
        try:
            rows = _csv_rows(data)
        except csv.Error as exc:
            raise _error(["data"], f"the CSV cannot be read: {exc}") from None
    else:
        raise _error(["format"], f"format must be jsonl or csv, got {fmt!r}")
    if len(rows) > MAX_PREDICTIONS:
        raise _error(["data"], f"at most {MAX_PREDICTIONS} predictions per upload, got {len(rows)}")
    return rows


def _csv_rows(data: str) -> list[dict[str, Any]]:
    rows = []
    reader = csv.DictReader(io.StringIO(data, newline=""))
    if not reader.fieldnames or "task" not in reader.fieldnames or "answer" not in reader.fieldnames:
        raise _error(["data"], "the CSV needs a header with columns task, answer (and optionally score)")
    for n, record in enumerate(reader, start=2):
        try:
            answer = json.loads(record["answer"] or "")
        except json.JSONDecodeError:
            raise _error(["data", n], f"row {n}: answer must be the answer as JSON, "
                         'e.g. {"closer": 1}') from None
        rows.append(_row({"task": record["task"], "answer": answer, "score": record.get("score") or None}, n))
    return rows


def _row(item: dict, n: int) -> dict[str, Any]:
    if "task" in item and "task_id" in item:
        raise _error(["data", n], f"line {n}: give task (external id) or task_id, not both")
    if "task_id" in item:
        if isinstance(item["task_id"], bool) or not isinstance(item["task_id"], int):
            raise _error(["data", n], f"line {n}: task_id must be an integer")
        task: Any = ("id", item["task_id"])
    elif isinstance(item.get("task"), (str, int)) and not isinstance(item.get("task"), bool):
        task = ("external", str(item["task"]))
    else:
        raise _error(["data", n], f"line {n}: task (the task's external id) or task_id is required")
    score = item.get("score")
    if score is not None:
        try:
            score = float(score)
        except (TypeError, ValueError):
            raise _error(["data", n], f"line {n}: score must be a number") from None
        if not math.isfinite(score) or not 0.0 <= score <= 1.0:
            raise _error(["data", n], f"line {n}: score must be between 0 and 1, got {score}")
    extra = set(item) - {"task", "task_id", "answer", "score"}
    if extra:
        raise _error(["data", n], f"line {n}: unknown fields {sorted(extra)}")
    return {"task": task, "answer": item.get("answer"), "score": score, "line": n}


def machine_worker(session: Session, predictor: str, now: datetime) -> Worker:
    if not PREDICTOR_NAME.match(predictor):
        raise _error(["predictor"], "predictor must be 1-100 letters, digits, '.', '_' or '-', starting with a "
                     "letter or digit")
    worker = session.scalars(select(Worker).where(Worker.source == MACHINE_SOURCE,
                                                  Worker.external_id == predictor)).first()
    if worker is None:
        worker = Worker(source=MACHINE_SOURCE, external_id=predictor, blocked=False, flagged=False, skill={},
                        created_at=now)
        session.add(worker)
        session.flush()
    return worker


def import_predictions(session: Session, project: Project, predictor: str, data: str, fmt: str,
                       now: datetime) -> dict[str, Any]:
    """Store (or replace) the predictor's votes; every row is checked before any is written."""
    rows = parse_predictions(data, fmt)
    if not rows:
        raise _error(["data"], "no predictions in the upload")
    by_external: dict[str, Task] = {}
    by_id: dict[int, Task] = {}
    externals = [r["task"][1] for r in rows if r["task"][0] == "external"]
    ids = [r["task"][1] for r in rows if r["task"][0] == "id"]
    for chunk in range(0, len(externals), 1000):
        for task in session.scalars(select(Task).where(Task.project_id == project.id,
                                                       Task.external_id.in_(externals[chunk:chunk + 1000]))):
            by_external[task.external_id or ""] = task
    for chunk in range(0, len(ids), 1000):
        for task in session.scalars(select(Task).where(Task.project_id == project.id,
                                                       Task.id.in_(ids[chunk:chunk + 1000]))):
            by_id[task.id] = task
    resolved: dict[int, tuple[Task, dict, float | None]] = {}
    for row in rows:
        key_kind, key = row["task"]
        task = (by_external if key_kind == "external" else by_id).get(key)
        if task is None:
            raise _error(["data", row["line"]], f"line {row['line']}: no task {key!r} in project {project.id}")
        try:
            answer = validate_answer(project.kind, task.payload, row["answer"])
        except ServiceError as exc:
            details = exc.detail if isinstance(exc.detail, list) else [{"msg": str(exc.detail)}]
            raise _error(["data", row["line"]], f"line {row['line']}: the answer does not fit the task: "
                         + "; ".join(str(d.get("msg")) for d in details)) from None
        resolved[task.id] = (task, answer, row["score"])  # a task given twice: the last line wins
    worker = machine_worker(session, predictor, now)
    existing = {v.task_id: v for v in session.scalars(select(MachineVote).where(
        MachineVote.project_id == project.id, MachineVote.worker_id == worker.id))}
    for task_id, (_, answer, score) in resolved.items():
        vote = existing.get(task_id)
        if vote is None:
            session.add(MachineVote(project_id=project.id, task_id=task_id, worker_id=worker.id, answer=answer,
                                    score=score, created_at=now))
        else:
            vote.answer, vote.score, vote.created_at = answer, score, now
    session.flush()
    from app.services.adaptive import refresh_risks

    scored = refresh_risks(session, project)
    session.commit()
    return {"predictor": predictor, "worker": f"{MACHINE_SOURCE}:{predictor}", "stored": len(resolved),
            "tasks_scored": scored}


def machine_votes(session: Session, project_id: int,
                  task_id: int | None = None) -> list[tuple[int, str, dict, float | None]]:
    """`(task id, predictor, answer, score)` of the project's (or one task's) machine votes."""
    query = (select(Worker.external_id, MachineVote.answer, MachineVote.score, MachineVote.task_id)
             .join(Worker, Worker.id == MachineVote.worker_id)
             .where(MachineVote.project_id == project_id, Worker.blocked.is_(False)))
    if task_id is not None:
        query = query.where(MachineVote.task_id == task_id)
    return [(task, name, answer, score) for name, answer, score, task in
            session.execute(query.order_by(MachineVote.id))]


def machine_vote_rows(session: Session, project_id: int) -> Iterator[dict[str, Any]]:
    """The project's machine votes as the API lists them, each marked `"machine": true`."""
    query = (select(MachineVote.task_id, Task.external_id, Worker.external_id, MachineVote.answer, MachineVote.score,
                    MachineVote.created_at)
             .join(Worker, Worker.id == MachineVote.worker_id).join(Task, Task.id == MachineVote.task_id)
             .where(MachineVote.project_id == project_id).order_by(MachineVote.id))
    for task_id, external, predictor, answer, score, created in session.execute(query):
        yield {"task_id": task_id, "task_external_id": external, "worker": f"{MACHINE_SOURCE}:{predictor}",
               "worker_source": MACHINE_SOURCE, "machine": True, "answer": answer, "score": score,
               "submitted_at": created.isoformat()}


def machine_votes_jsonl(session: Session, project_id: int) -> Iterator[str]:
    for row in machine_vote_rows(session, project_id):
        yield json.dumps(row) + "\n"
