"""The workers tab (flags, sorting, suspicious groups), a worker's page, blocking and reviewing answers."""
from __future__ import annotations

from typing import Annotated

from fastapi import Form, HTTPException, Query, Request
from fastapi.responses import HTMLResponse, Response

from app import console_auth as auth
from app.deps import SessionDep
from app.models import Worker
from app.routers.console.common import ConsoleDep, PostDep, back, page, router, skill_text
from app.security import escaped_id
from app.services import console_views as views
from app.services import projects as project_svc
from app.services import suspicious as suspicious_svc
from app.worker_core import review

SORT_PATTERN = "^(" + "|".join(views.WORKER_SORTS) + ")$"


@router.get("/projects/{project_id}/workers", response_class=HTMLResponse)
def workers_page(project_id: int, request: Request, console: ConsoleDep, session: SessionDep,
                 sort: str = Query("answers", pattern=SORT_PATTERN),
                 dir: str | None = Query(None, pattern="^(asc|desc)$")) -> HTMLResponse:
    project = project_svc.get_project(session, project_id)
    found = suspicious_svc.suspicious(session, project_id)
    descending = None if dir is None else dir == "desc"
    rows = views.worker_rows(session, project, sort=sort, descending=descending, suspicious=found,
                             min_seconds_on_task=request.app.state.settings.min_seconds_on_task)
    for row in rows:
        row["skill_text"] = skill_text(row["skill"])
    if descending is None:
        descending = sort in views.FIRST_DESCENDING
    return page(request, console, "workers.html", tab="workers", project=project, workers=rows, sort=sort,
                descending=descending, first_descending=views.FIRST_DESCENDING, suspicious=found)


@router.post("/workers/{worker_id}/block")
def block_worker(worker_id: int, console: PostDep, session: SessionDep,
                 reason: Annotated[str, Form(max_length=2000)] = "",
                 next: Annotated[str, Form(max_length=2000)] = "") -> Response:
    project_svc.set_worker_blocked(session, worker_id, True, reason or "blocked in the console")
    return back(auth.safe_next(next or f"/admin/workers/{worker_id}"))


@router.post("/workers/{worker_id}/unblock")
def unblock_worker(worker_id: int, console: PostDep, session: SessionDep,
                   next: Annotated[str, Form(max_length=2000)] = "") -> Response:
    project_svc.set_worker_blocked(session, worker_id, False)
    return back(auth.safe_next(next or f"/admin/workers/{worker_id}"))


@router.post("/assignments/{assignment_id}/review")
def review_answer(assignment_id: str, console: PostDep, session: SessionDep,
                  decision: Annotated[str, Form(max_length=20)] = "",
                  next: Annotated[str, Form(max_length=2000)] = "") -> Response:
    """Approve or reject one answer, as `POST /api/v1/assignments/{id}/approve|reject` does."""
    if decision not in ("approve", "reject"):
        raise HTTPException(422, "decision must be approve or reject")
    review.review_assignment(session, assignment_id, decision)
    return back(auth.safe_next(next))


@router.get("/workers/{worker_id}", response_class=HTMLResponse)
def worker_page(worker_id: int, request: Request, console: ConsoleDep, session: SessionDep,
                project: int | None = None) -> HTMLResponse:
    worker = session.get(Worker, worker_id)
    if worker is None:
        raise HTTPException(404, f"worker {worker_id} not found")
    skills = {pid: skill_text(s) for pid, s in sorted((worker.skill or {}).items())}
    return page(request, console, "worker.html", worker=worker, shown_as=escaped_id(worker.external_id),
                skills=skills, project_filter=project, answers=views.worker_answers(session, worker_id, project),
                keypoint_errors=views.keypoint_errors(session, worker_id, project))
