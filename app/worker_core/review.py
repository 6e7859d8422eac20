"""Review: an admin approves or rejects a submitted answer; a rejection frees the slot and drops the vote."""
from __future__ import annotations

from datetime import datetime

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.clock import utcnow
from app.models import Assignment, Task
from app.services.errors import Conflict, NotFound
from app.statuses import AssignmentStatus, TaskStatus

REVIEWABLE = (AssignmentStatus.SUBMITTED, AssignmentStatus.APPROVED, AssignmentStatus.REJECTED)


def _for_update(stmt, session: Session):
    return stmt.with_for_update() if session.get_bind().dialect.name == "postgresql" else stmt


def review_assignment(session: Session, assignment_id: str, decision: str,
                      now: datetime | None = None) -> Assignment:
    """Approve or reject a submitted answer (`decision`: "approve" or "reject"), in the session's own
    transaction. Counting a rejected answer again is refused when its slot was given to another worker."""
    assignment = session.get(Assignment, assignment_id)
    if assignment is None:
        raise NotFound(f"assignment {assignment_id} not found")
    if assignment.status not in REVIEWABLE:
        raise Conflict(f"assignment is {assignment.status}; only submitted answers can be reviewed")
    new_status = AssignmentStatus.APPROVED if decision == "approve" else AssignmentStatus.REJECTED
    if new_status == assignment.status:
        session.commit()
        return assignment
    task = session.scalars(_for_update(select(Task).where(Task.id == assignment.task_id), session)).one()
    if new_status == AssignmentStatus.REJECTED:
        task.answers_count -= 1
        if task.status == TaskStatus.COMPLETE and task.answers_count < task.required_answers:
            task.status = TaskStatus.OPEN
    elif assignment.status == AssignmentStatus.REJECTED:
        # The rejection freed the slot; if another answer or a live lease took it, counting this one again
        # would give the task more votes than it needs.
        leased = session.scalar(select(func.count()).select_from(Assignment).where(
            Assignment.task_id == task.id, Assignment.status == AssignmentStatus.LEASED,
            Assignment.expires_at > (now or utcnow())))
        if task.answers_count + leased >= task.required_answers:
            session.rollback()
            raise Conflict("this answer's slot was given to another worker after it was rejected; "
                           "it cannot count again")
        task.answers_count += 1
        if task.answers_count >= task.required_answers and task.status == TaskStatus.OPEN:
            task.status = TaskStatus.COMPLETE
    assignment.status = new_status
    session.commit()
    return assignment
