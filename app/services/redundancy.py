"""How many answers a task needs: fixed k, or adaptive (stop once the crowd model is sure enough)."""
from __future__ import annotations

from sqlalchemy.orm import Session

from app.models import Project, Task
from app.services.adaptive import needs_more_votes
from app.statuses import TaskStatus


def next_state(session: Session, project_id: int, task_id: int, answers_count: int, required: int,
               adaptive: bool) -> tuple[str, int]:
    """(status, required answers) of a task that now counts `answers_count` answers, the new one included.

    Called by the refit job for a task waiting for its decision (app/services/refits.py), or, on the
    plain path (`after_answer_inline`), in the answer's transaction after the answer row is written."""
    if answers_count < required:
        return TaskStatus.OPEN, required
    if adaptive:
        if needs_more_votes(session, session.get(Project, project_id), session.get(Task, task_id)):
            return TaskStatus.OPEN, answers_count + 1
    return TaskStatus.COMPLETE, required
