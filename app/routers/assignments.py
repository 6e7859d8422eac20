"""Worker routes (lease, answer, return) and the admin review of assignments and workers."""
from __future__ import annotations

from fastapi import APIRouter, Request, Response
from anyio import to_thread

from app.deps import AdminDep, ClockDep, SessionDep
from app.schemas import AnswerIn, AnswerOut, BlockIn, LeaseOut, LeaseRequest, ReturnIn, StatusOut, TaskForWorker, WorkerOut
from app.services import projects as project_svc
from app.services import builds, scheduling

router = APIRouter(prefix="/api/v1")


@router.post("/projects/{project_id}/assignments", status_code=201, response_model=LeaseOut,
             responses={204: {"description": "nothing is left for this worker"},
                        403: {"description": "the worker is blocked"}}, tags=["worker"])
async def lease(project_id: int, body: LeaseRequest, request: Request, clock: ClockDep):
    request.app.state.rate_limiter.check(request, body.worker_id)
    leased = await to_thread.run_sync(_lease, request.app.state.sessionmaker, project_id, body, clock(),
                                      limiter=request.app.state.db_limiter)
    if leased is None:
        return Response(status_code=204)
    return LeaseOut(assignment_id=leased.assignment_id, submit_token=leased.submit_token,
                    expires_at=leased.expires_at,
                    task=TaskForWorker(id=leased.task_id, kind=leased.kind, payload=leased.payload,
                                      external_id=leased.external_id))


@router.post("/assignments/{assignment_id}/answer", response_model=AnswerOut, tags=["worker"],
             responses={403: {"description": "wrong submit token or blocked worker"},
                        409: {"description": "lease expired and slot taken, or already answered"},
                        422: {"description": "the answer does not fit the task"}})
async def answer(assignment_id: str, body: AnswerIn, request: Request, clock: ClockDep) -> AnswerOut:
    request.app.state.rate_limiter.check(request, assignment_id)
    result = await to_thread.run_sync(_answer, request.app.state.sessionmaker, assignment_id, body, clock,
                                      request.app.state.settings.min_seconds_on_task,
                                      limiter=request.app.state.db_limiter)
    return AnswerOut(status="submitted", receipt=result.receipt, task_complete=result.task_complete,
                     duplicate=result.duplicate)


# The two hot routes are `async def` and do all their database work in ONE thread-pool call: a sync
# route plus a sync session dependency cost three thread hops per request, more CPU than the SQL.
def _lease(make_session, project_id: int, body: LeaseRequest, now):
    with make_session() as session:
        return scheduling.lease_next(session, project_id, body.source, body.worker_id, now)


def _answer(make_session, assignment_id: str, body: AnswerIn, clock, min_seconds_on_task: float):
    with make_session() as session:
        result = scheduling.submit_answer(session, assignment_id, body.submit_token, body.answer,
                                          body.client_submission_id, body.active_ms, clock(),
                                          min_seconds_on_task=min_seconds_on_task)
        if result.task_complete and not result.duplicate:
            # A build's next stage starts as soon as its current stage is done.
            builds.advance_for_project(session, result.project_id, clock())
        return result


@router.post("/assignments/{assignment_id}/return", response_model=StatusOut, tags=["worker"])
def return_assignment(assignment_id: str, body: ReturnIn, session: SessionDep) -> StatusOut:
    scheduling.return_assignment(session, assignment_id, body.submit_token)
    return StatusOut(status="returned")


@router.post("/assignments/{assignment_id}/approve", response_model=StatusOut, tags=["admin: review"])
def approve(assignment_id: str, session: SessionDep, _: AdminDep) -> StatusOut:
    return StatusOut(status=scheduling.review_assignment(session, assignment_id, "approve").status)


@router.post("/assignments/{assignment_id}/reject", response_model=StatusOut, tags=["admin: review"])
def reject(assignment_id: str, session: SessionDep, _: AdminDep) -> StatusOut:
    return StatusOut(status=scheduling.review_assignment(session, assignment_id, "reject").status)


def _worker_out(w) -> WorkerOut:
    return WorkerOut(id=w.id, worker_id=w.external_id, source=w.source, blocked=w.blocked, flagged=w.flagged)


@router.post("/workers/{worker_id}/block", response_model=WorkerOut, tags=["admin: review"])
def block(worker_id: int, session: SessionDep, _: AdminDep, body: BlockIn | None = None) -> WorkerOut:
    return _worker_out(project_svc.set_worker_blocked(session, worker_id, True, body.reason if body else None))


@router.post("/workers/{worker_id}/unblock", response_model=WorkerOut, tags=["admin: review"])
def unblock(worker_id: int, session: SessionDep, _: AdminDep) -> WorkerOut:
    return _worker_out(project_svc.set_worker_blocked(session, worker_id, False))
