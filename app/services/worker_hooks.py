"""What the services do around an answer, registered into the worker core (app/worker_core/hooks.py).

Called once at startup by every process that answers: the app (`create_app`), its database process
(`child_setup`), and scripts or tests that answer through `submit_answer`. Installing twice is harmless."""
from __future__ import annotations

from sqlalchemy.orm import Session

from app import jobs
from app.models import Project, Worker
from app.services import gold, redundancy
from app.worker_core import hooks
from app.worker_core.requests import SubmitResult
from app.worker_core.worker_sql import WorkerTx


def _adaptive_completion(session: Session, project_id: int, task_id: int, answers_count: int,
                         required: int) -> tuple[str, int]:
    return redundancy.next_state(session, project_id, task_id, answers_count, required, adaptive=True)


def _gold_answered(session: Session, project_id: int, worker_id: int) -> None:
    project, worker = session.get(Project, project_id), session.get(Worker, worker_id)
    assert project is not None and worker is not None
    gold.enforce_gold_threshold(session, project, worker)


def _queue_stage_advance(tx: WorkerTx, result: SubmitResult) -> None:
    """The answer that completes a build's stage queues the stage transition as a job (app/jobs), in the
    answer's transaction: the next stage's consolidation runs after the commit, on a job runner, never
    inside the group commit."""
    if result.task_complete and result.build_id is not None:
        assert result.project_id is not None
        jobs.enqueue_advance_in(tx, result.project_id)


def install() -> None:
    hooks.register(completion=_adaptive_completion, gold_answered=_gold_answered,
                   after_answer=[_queue_stage_advance])
