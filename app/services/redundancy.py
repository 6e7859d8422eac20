"""How many answers a task needs: fixed k, or adaptive (stop once the crowd model is sure enough)."""
from __future__ import annotations

from sqlalchemy.orm import Session

from app.models import Project, Task


def update_task_requirement(session: Session, project: Project, task: Task) -> None:
    """Called in the answer's transaction, after `task.answers_count` counts the new answer."""
    if task.answers_count < task.required_answers:
        return
    if project.adaptive:
        from app.services.adaptive import needs_more_votes

        if needs_more_votes(session, project, task):
            task.required_answers = task.answers_count + 1
            return
    task.status = "complete"
