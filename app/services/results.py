"""The per-task results of a consolidation run: one `consolidation_results` row per (run, task).

The one place that reads and writes them. A record is the JSON object the method made for the task
(`{"label": ..., "confidence": ..., ...}`); an author's correction adds `override` (the fields it
replaces) and `override_note` / `override_by` to it, and sets the row's `overridden` flag, so that
the corrections of a run are found without reading its other rows; each write also keeps the row's
`confidence` (`TaskKind.confidence` of the record), which the console's "low confidence" filter reads.

Bulk reads go in task-id order in keyset batches of plain rows (no ORM objects, so nothing
accumulates in the identity map); `as_dict` is for the small reads of the API and the console.
"""
from __future__ import annotations

from typing import Any, Callable, Iterable, Iterator

from sqlalchemy import func, insert, select, update
from sqlalchemy.orm import Session

from annotation_tasks import get_kind
from app.db import keyset_batches
from app.models import Consolidation, ConsolidationResult, Project

RESULT_BATCH = 2_000  # rows per insert or per read
OVERRIDE_FIELDS = ("override", "override_note", "override_by")

_R = ConsolidationResult
_TABLE = ConsolidationResult.__table__  # Core executemany: no ORM bookkeeping per row


def _confidence_of_run(session: Session, consolidation_id: int) -> Callable[[dict | None], float | None]:
    """The `TaskKind.confidence` of the run's project's kind."""
    kind = session.scalar(select(Project.kind).join(Consolidation, Consolidation.project_id == Project.id)
                          .where(Consolidation.id == consolidation_id))
    return get_kind(kind).confidence


def write(session: Session, consolidation_id: int, items: Iterable[tuple[int, dict]], *,
          batch: int = RESULT_BATCH) -> int:
    """Insert the results `(task_id, record)` of a run (whose row is flushed) in executemany batches
    of `batch` rows; `items` may be a generator, only one batch is held. Returns the number written."""
    confidence = _confidence_of_run(session, consolidation_id)
    rows: list[dict] = []
    n = 0
    for task_id, record in items:
        rows.append({"consolidation_id": consolidation_id, "task_id": int(task_id), "result": record,
                     "overridden": "override" in record, "confidence": confidence(record)})
        if len(rows) >= batch:
            session.execute(insert(_TABLE), rows)
            n += len(rows)
            rows = []
    if rows:
        session.execute(insert(_TABLE), rows)
        n += len(rows)
    return n


def get(session: Session, consolidation_id: int, task_id: int) -> dict | None:
    """One task's record (with its override fields, if any), or None when the run has none."""
    return session.scalar(select(_R.result).where(_R.consolidation_id == consolidation_id, _R.task_id == task_id))


def batches(session: Session, consolidation_id: int, *, batch: int = RESULT_BATCH,
            overridden_only: bool = False) -> Iterator[list[tuple[int, dict]]]:
    """The run's `(task_id, record)` in task-id order, a list of at most `batch` rows at a time."""
    stmt = select(_R.task_id, _R.result).where(_R.consolidation_id == consolidation_id)
    if overridden_only:
        stmt = stmt.where(_R.overridden.is_(True))
    for rows in keyset_batches(session, stmt, _R.task_id, batch):
        yield [(task_id, record) for task_id, record in rows]


def iterate(session: Session, consolidation_id: int, *, batch: int = RESULT_BATCH) -> Iterator[tuple[int, dict]]:
    """The run's `(task_id, record)` in task-id order, read in keyset batches."""
    for rows in batches(session, consolidation_id, batch=batch):
        yield from rows


def between(session: Session, consolidation_id: int, first: int, last: int) -> dict[int, dict]:
    """`{task_id: record}` of the run's tasks with `first <= task_id <= last` (one primary-key range):
    what an export reads for one keyset batch of tasks."""
    return dict(session.execute(
        select(_R.task_id, _R.result).where(_R.consolidation_id == consolidation_id, _R.task_id >= first,
                                            _R.task_id <= last)).all())


def as_dict(session: Session, consolidation_id: int) -> dict[str, dict]:
    """All of the run's records as `{"<task_id>": record}` in task-id order (the API's `results`)."""
    return {str(task_id): record for task_id, record in iterate(session, consolidation_id)}


def count(session: Session, consolidation_id: int) -> int:
    return counts(session, [consolidation_id]).get(consolidation_id, 0)


def counts(session: Session, consolidation_ids: Iterable[int]) -> dict[int, int]:
    """`{run id: number of task results}` for the given runs (0 for a run without results)."""
    ids = list(consolidation_ids)
    if not ids:
        return {}
    found = dict(session.execute(select(_R.consolidation_id, func.count())
                                 .where(_R.consolidation_id.in_(ids)).group_by(_R.consolidation_id)).all())
    return {i: int(found.get(i, 0)) for i in ids}


def overrides(session: Session, consolidation_id: int) -> dict[str, Any]:
    """`{"<task_id>": override}` of the run's corrected tasks, in task-id order."""
    return {str(task_id): record["override"]
            for rows in batches(session, consolidation_id, overridden_only=True)
            for task_id, record in rows if isinstance(record, dict) and "override" in record}


def effective(record: dict | None) -> dict | None:
    """The record as exports use it: the override's fields replace the method's."""
    if record is None:
        return None
    return {**record, **record["override"]} if "override" in record else record


def without_override(record: dict) -> dict:
    return {k: v for k, v in record.items() if k not in OVERRIDE_FIELDS}


def put(session: Session, consolidation_id: int, task_id: int, record: dict) -> None:
    """Replace one task's record (which must exist)."""
    session.execute(update(_R).where(_R.consolidation_id == consolidation_id, _R.task_id == task_id)
                    .values(result=record, overridden="override" in record,
                            confidence=_confidence_of_run(session, consolidation_id)(record)))


def set_override(session: Session, consolidation_id: int, task_id: int, value: dict, *, note: str | None = None,
                 by: str | None = None, fresh: bool = False) -> dict | None:
    """Correct one task's result: `override` = value, plus `override_note` / `override_by` when given.
    `fresh` drops the previous correction's fields first (else a note or author of it stays). Returns
    the new record, or None when the run has no result for the task (nothing is written)."""
    record = get(session, consolidation_id, task_id)
    if record is None:
        return None
    record = {**(without_override(record) if fresh else record), "override": value}
    if by is not None:
        record["override_by"] = by
    if note:
        record["override_note"] = note
    put(session, consolidation_id, task_id, record)
    return record


def clear_override(session: Session, consolidation_id: int, task_id: int) -> dict | None:
    """Remove one task's correction (its override fields). Returns the record, or None without one."""
    record = get(session, consolidation_id, task_id)
    if record is None:
        return None
    record = without_override(record)
    put(session, consolidation_id, task_id, record)
    return record
