"""What the services do around an answer, registered into the worker core (app/worker_core/hooks.py).

Called once at startup by every process that answers: the app (`create_app`), its database process
(`child_setup`), and scripts or tests that answer through `submit_answer`. Installing twice is harmless."""
from __future__ import annotations

from sqlalchemy.orm import Session

from app import jobs
from app.services import gold, redundancy
from app.worker_core import hooks
from app.worker_core.requests import SubmitResult
from app.worker_core.worker_sql import WorkerTx


def _adaptive_completion(session: Session, project_id: int, task_id: int, answers_count: int,
                         required: int) -> tuple[str, int]:
    return redundancy.next_state(session, project_id, task_id, answers_count, required, adaptive=True)


def _gold_answered(session: Session, project_id: int, worker_id: int) -> None:
    gold.check_worker(session, project_id, worker_id)


def _queue_stage_advance(tx: WorkerTx, result: SubmitResult) -> None:
    """The answer that completes a build's stage queues the stage transition as a job (app/jobs), in the
    answer's transaction: the next stage's consolidation runs after the commit, on a job runner, never
    inside the group commit."""
    if result.task_complete and result.build_id is not None:
        assert result.project_id is not None
        jobs.enqueue_advance_in(tx, result.project_id)


def _queue_refit(tx: WorkerTx, result: SubmitResult) -> None:
    """An answer that brought an adaptive task to its required answers queues its project's refit job,
    coalesced (one pending a project), which decides the task (app/services/refits.py)."""
    if result.awaiting_decision:
        assert result.project_id is not None
        jobs.enqueue_coalesced_in(tx, "refit", jobs.refit_key(result.project_id), {"project_id": result.project_id})


def _queue_gold_check(tx: WorkerTx, result: SubmitResult) -> None:
    """A gold task's answer queues its worker's gold check (coalesced per project and worker): a worker
    below the project's gold accuracy is blocked by the job, one job after the answer that showed it."""
    if result.gold_worker_id is not None:
        assert result.project_id is not None
        jobs.enqueue_coalesced_in(tx, "gold", jobs.gold_key(result.project_id, result.gold_worker_id),
                                  {"project_id": result.project_id, "worker_id": result.gold_worker_id})


def install(inline: bool = False) -> None:
    """`inline`: the plain path (setting `after_answer_inline`), deciding adaptive tasks and checking gold
    inside the answer's transaction, for the differential tests and benchmarks."""
    hooks.register(completion=_adaptive_completion, gold_answered=_gold_answered,
                   after_answer=[_queue_refit, _queue_gold_check, _queue_stage_advance], inline=inline)
