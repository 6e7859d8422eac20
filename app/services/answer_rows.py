"""Answers read in columns: one statement, plain tuples, the answer as its stored JSON text.

What the exports' votes files and the `/answers` stream are made of, at the speed the database reads:
no ORM object, no decoded answer or datetime per row (on SQLite a time is rewritten from its stored
text to the ISO 8601 that `datetime.isoformat()` gives). The plain readers
(`projects.iter_answer_records`) stay the reference: the tests compare both, byte for byte.
"""
from __future__ import annotations

import csv
import io
import json
from json.encoder import encode_basestring_ascii
from typing import Any, Iterator

from sqlalchemy import String, Text, cast, select, type_coerce
from sqlalchemy.orm import Session

from app.models import Answer, Assignment, Task, Worker
from exports._io import loads

BATCH = 4_096  # rows fetched at a time (and lines per chunk of a stream)
ANSWER_CACHE = 4_096  # distinct answer texts remembered before the memo starts afresh
_SQLITE_STORED = 26  # len("2026-01-05 09:00:03.000000"): how SQLAlchemy stores a datetime in SQLite


def _sqlite_iso(column):
    """SQL that rewrites SQLAlchemy's stored SQLite datetime ("YYYY-MM-DD HH:MM:SS.ffffff", naive
    UTC) as `isoformat()` of the aware datetime it reads back as (no fraction when it is zero);
    NULL for a text of any other shape, which `_typed_iso` then reads the plain way."""
    from sqlalchemy import and_, case, func, literal

    raw = type_coerce(column, String)
    shaped = and_(func.length(raw) == _SQLITE_STORED, func.substr(raw, 11, 1) == " ", func.substr(raw, 20, 1) == ".")
    return case((and_(shaped, func.substr(raw, 20) == ".000000"),
                 func.substr(raw, 1, 10) + literal("T") + func.substr(raw, 12, 8) + literal("+00:00")),
                (shaped, func.substr(raw, 1, 10) + literal("T") + func.substr(raw, 12) + literal("+00:00")),
                else_=None)


def _statement(session: Session, project_ids: list[int], *, ids: bool, order: str, pseudonymous: bool = False):
    """(answer id,)? project_id, task_id, task external id, worker id, worker source, answer JSON,
    started_at, submitted_at, active_ms, assignment_id, status(, flagged_fast)? and whether the times
    come as text (SQLite) or as datetimes."""
    sqlite = session.get_bind().dialect.name == "sqlite"
    if sqlite:
        answer, started, submitted = type_coerce(Answer.answer, Text), _sqlite_iso(Answer.started_at), \
            _sqlite_iso(Answer.submitted_at)
    else:
        answer, started, submitted = cast(Answer.answer, Text), Answer.started_at, Answer.submitted_at
    worker = Worker.pseudonym if pseudonymous else Worker.external_id
    columns = [Answer.project_id, Answer.task_id, Task.external_id, worker, Worker.source, answer, started,
               submitted, Answer.active_ms, Answer.assignment_id, Assignment.status]
    if ids:
        columns = [Answer.id, *columns, Answer.flagged_fast]
    stmt = (select(*columns).join(Task, Task.id == Answer.task_id).join(Worker, Worker.id == Answer.worker_id)
            .join(Assignment, Assignment.id == Answer.assignment_id).where(Answer.project_id.in_(project_ids)))
    stmt = stmt.order_by(Answer.project_id, Answer.task_id) if order == "task" else stmt.order_by(Answer.id)
    return stmt, sqlite


def _typed_iso(session: Session, assignment_id: str) -> tuple[str, str]:
    """The plain reading of one answer's times (a stored text of an unusual shape)."""
    started, submitted = session.execute(select(Answer.started_at, Answer.submitted_at)
                                         .where(Answer.assignment_id == assignment_id)).one()
    return started.isoformat(), submitted.isoformat()


def _rows(session: Session, project_ids: list[int], *, ids: bool, order: str,
          pseudonymous: bool = False) -> Iterator[list[tuple]]:
    stmt, sqlite = _statement(session, project_ids, ids=ids, order=order, pseudonymous=pseudonymous)
    at = 7 if ids else 6  # started_at's position
    result = session.connection().execute(stmt.execution_options(yield_per=BATCH))
    for part in result.partitions():
        if sqlite:
            if any(r[at] is None or r[at + 1] is None for r in part):
                part = [r if r[at] is not None and r[at + 1] is not None else
                        (*r[:at], *_typed_iso(session, r[at + 3]), *r[at + 2:]) for r in part]
        else:
            part = [(*r[:at], r[at].isoformat(), r[at + 1].isoformat(), *r[at + 2:]) for r in part]
        yield part


def vote_rows(session: Session, project_ids: list[int], *, pseudonymous: bool = False) -> Iterator[tuple]:
    """The projects' answers as `exports.votes.write_vote_rows` takes them: `VOTE_FIELDS` tuples with
    the answer's stored JSON and ISO 8601 times, in (project_id, task_id) order, one statement. With
    `pseudonymous`, the worker is its stored pseudonym (app/services/pseudonyms.py: `assign` first)."""
    for part in _rows(session, project_ids, ids=False, order="task", pseudonymous=pseudonymous):
        yield from part


# -- GET /projects/{id}/answers ---------------------------------------------------------------------

# `json.dumps(record, sort_keys=True)` of `projects.iter_answer_records`' record, assembled.
_JSONL = ('{"active_ms": %s, "answer": %s, "answer_id": %s, "assignment_id": %s, "flagged_fast": %s, '
          '"project_id": %s, "started_at": %s, "status": %s, "submitted_at": %s, "task_external_id": %s, '
          '"task_id": %s, "worker_id": %s, "worker_source": %s}')
CSV_COLUMNS = ["project_id", "task_id", "task_external_id", "worker_id", "worker_source", "answer", "started_at",
               "submitted_at", "active_ms", "assignment_id", "status"]


def _answer_text(raw: Any) -> str:
    """`json.dumps(answer, sort_keys=True)` of the answer SQLAlchemy would decode from `raw`."""
    return json.dumps(loads(raw), sort_keys=True)


def _scalar(value: Any) -> str:
    """`json.dumps` of a plain scalar."""
    if value is None:
        return "null"
    if value is True or value is False:
        return "true" if value else "false"
    if type(value) is str:
        return encode_basestring_ascii(value)
    return json.dumps(value)


def answers_jsonl(session: Session, project_id: int) -> Iterator[str]:
    """The project's answers in answer order as JSON lines, a batch of lines per chunk: the bytes of
    `json.dumps(record, sort_keys=True) + "\\n"` for each record of `iter_answer_records`."""
    cache: dict = {}
    enc, line_of, scalar = encode_basestring_ascii, _JSONL, _scalar
    for part in _rows(session, [project_id], ids=True, order="answer"):
        lines = []
        for (answer_id, pid, tid, ext, worker, source, raw, started, submitted, active, aid, status,
             flagged) in part:
            answer = _cached_answer(cache, raw)
            # Integer columns give ints, whose text is their JSON.
            lines.append(line_of % (
                "null" if active is None else active, answer, answer_id, enc(aid),
                "true" if flagged else "false" if flagged is not None else "null", pid, enc(started),
                enc(status), enc(submitted), "null" if ext is None else scalar(ext), tid, enc(worker), enc(source)))
        lines.append("")
        yield "\n".join(lines)


def _cached_answer(cache: dict, raw) -> str:
    """The answer's JSON text, decoded once per distinct stored text (the cache is bounded)."""
    answer = cache.get(raw)
    if answer is None:
        answer = _answer_text(raw)
        if len(cache) >= ANSWER_CACHE:
            cache.clear()
        cache[raw] = answer
    return answer


def answers_csv(session: Session, project_id: int) -> Iterator[str]:
    """The project's answers in answer order as CSV (what the route's csv.writer wrote row by row)."""
    cache: dict = {}
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(CSV_COLUMNS)
    for part in _rows(session, [project_id], ids=False, order="answer"):
        rows = []
        for row in part:
            raw = row[5]
            answer = _cached_answer(cache, raw)
            rows.append(["" if v is None else v for v in row[:5]] + [answer]
                        + ["" if v is None else v for v in row[6:]])
        writer.writerows(rows)
        yield buf.getvalue()
        buf.seek(0)
        buf.truncate()
    yield buf.getvalue()
