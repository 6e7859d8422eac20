"""The workers tab, a worker's page, and blocking."""
from __future__ import annotations

from typing import Annotated

from fastapi import Form, HTTPException, Request
from fastapi.responses import HTMLResponse, Response

from app import console_auth as auth
from app.deps import SessionDep
from app.models import Worker
from app.routers.console.common import ConsoleDep, PostDep, back, page, router, skill_text
from app.services import console_views as views
from app.services import projects as project_svc


@router.get("/projects/{project_id}/workers", response_class=HTMLResponse)
def workers_page(project_id: int, request: Request, console: ConsoleDep, session: SessionDep) -> HTMLResponse:
    project = project_svc.get_project(session, project_id)
    rows = views.worker_rows(session, project)
    for row in rows:
        row["skill_text"] = skill_text(row["skill"])
    return page(request, console, "workers.html", tab="workers", project=project, workers=rows)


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


@router.get("/workers/{worker_id}", response_class=HTMLResponse)
def worker_page(worker_id: int, request: Request, console: ConsoleDep, session: SessionDep,
                project: int | None = None) -> HTMLResponse:
    worker = session.get(Worker, worker_id)
    if worker is None:
        raise HTTPException(404, f"worker {worker_id} not found")
    skills = {pid: skill_text(s) for pid, s in sorted((worker.skill or {}).items())}
    return page(request, console, "worker.html", worker=worker, skills=skills, project_filter=project,
                answers=views.worker_answers(session, worker_id, project),
                keypoint_errors=views.keypoint_errors(session, worker_id, project))
