"""Reconciliation with the platform that pays: its submission list (Prolific's submissions export, an
MTurk assignment list) says which participants' work was approved, rejected or returned; the answers of
a rejected, returned or timed-out submission stop counting (their tasks' slots open again, consolidation
and exports drop them), those of an approved one are approved."""
from __future__ import annotations

import csv
import io

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.models import Assignment, Project, Worker, WorkerSession
from app.services.errors import Invalid, NotFound
from app.statuses import AssignmentStatus
from app.worker_core.review import review_assignment

# Column names as the platforms export them, lower-cased; the first one present is used.
_SUBMISSION = ("submission id", "session_id", "session id", "assignmentid", "assignment id", "assignment_id")
_PARTICIPANT = ("participant id", "participant_id", "prolific_pid", "workerid", "worker id", "worker_id")
_STATUS = ("status", "assignmentstatus", "assignment status")
DECISIONS = {"approved": "approve", "rejected": "reject", "returned": "reject", "timed-out": "reject",
             "timed out": "reject"}


def _column(header: list[str], names: tuple[str, ...]) -> int | None:
    lowered = [h.strip().lower() for h in header]
    return next((lowered.index(n) for n in names if n in lowered), None)


def import_submissions(session: Session, project_id: int, text: str) -> dict:
    """Apply a platform's submission list (CSV) to a project: counts of what it did, and the rows it could
    not match to a session of the project."""
    project = session.get(Project, project_id)
    if project is None:
        raise NotFound(f"project {project_id} not found")
    rows = list(csv.reader(io.StringIO(text.lstrip("\ufeff"))))
    if not rows:
        raise Invalid("the submission list is empty")
    header, *rows = rows
    sub_col, who_col, status_col = (_column(header, names) for names in (_SUBMISSION, _PARTICIPANT, _STATUS))
    if status_col is None or (sub_col is None and who_col is None):
        raise Invalid("the submission list needs a status column and a submission (or participant) id column")
    sessions = session.execute(select(WorkerSession, Worker.external_id).join(
        Worker, Worker.id == WorkerSession.worker_id).where(WorkerSession.project_id == project_id)).all()
    by_submission = {s.platform_session: s for s, _ in sessions if s.platform_session}
    by_participant = {eid: s for s, eid in sessions}
    counts = {"approved": 0, "rejected": 0, "skipped": 0}
    unmatched = []
    for row in rows:
        if not any(cell.strip() for cell in row):
            continue
        cell = lambda col, row=row: row[col].strip() if col is not None and col < len(row) else ""  # noqa: E731
        decision = DECISIONS.get(cell(status_col).lower())
        match = by_submission.get(cell(sub_col)) or by_participant.get(cell(who_col))
        if match is None:
            unmatched.append(cell(sub_col) or cell(who_col))
            continue
        if decision is None:  # awaiting review, submitted: nothing decided yet
            counts["skipped"] += 1
            continue
        done = session.scalars(select(Assignment.id).where(
            Assignment.project_id == project_id, Assignment.worker_id == match.worker_id,
            Assignment.status.in_((AssignmentStatus.SUBMITTED, AssignmentStatus.APPROVED,
                                   AssignmentStatus.REJECTED)))).all()
        for assignment_id in done:
            review_assignment(session, assignment_id, decision)
            counts["approved" if decision == "approve" else "rejected"] += 1
    return {**counts, "unmatched": unmatched[:100], "unmatched_count": len(unmatched)}
