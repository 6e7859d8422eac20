"""The overview tab (builds, projects, jobs) and a project's own page: its runs, exports, status, preview."""
from __future__ import annotations

import json
from typing import Annotated

from fastapi import BackgroundTasks, Form, HTTPException, Request
from fastapi.responses import HTMLResponse, Response

from app import jobs
from app.deps import ClockDep, SessionDep
from app.routers import annotate
from app.routers.console.common import ConsoleDep, PostDep, back, page, router
from app.services import console_views as views
from app.services import consolidate
from app.services import projects as project_svc
from app.statuses import ProjectStatus

STATUS_ACTIONS = {"start": ProjectStatus.ACTIVE, "pause": ProjectStatus.PAUSED, "retire": ProjectStatus.RETIRED}
PREVIEW_BANNER = "Preview of the project's first task, as a worker sees it: nothing is leased and Submit is disabled."


@router.get("", response_class=HTMLResponse, include_in_schema=False)
@router.get("/", response_class=HTMLResponse)
def overview(request: Request, console: ConsoleDep, session: SessionDep, clock: ClockDep) -> HTMLResponse:
    return page(request, console, "overview.html", **views.overview(session, clock()))


@router.get("/projects/{project_id}", response_class=HTMLResponse)
def project_page(project_id: int, request: Request, console: ConsoleDep, session: SessionDep,
                 clock: ClockDep) -> HTMLResponse:
    project = project_svc.get_project(session, project_id)
    return page(request, console, "project.html", tab="overview", project=project,
                **views.project_overview(session, project, clock()))


@router.get("/projects/{project_id}/preview", response_class=HTMLResponse)
def preview(project_id: int, request: Request, console: ConsoleDep, session: SessionDep) -> HTMLResponse:
    """The annotator's page with the project's first task, read-only: it leases nothing, so previewing a
    project never takes a task from its workers nor adds a worker."""
    project = project_svc.get_project(session, project_id)
    return annotate.preview_page(request, project, views.first_task_payload(session, project_id), PREVIEW_BANNER)


@router.post("/projects/{project_id}/status")
def set_status(project_id: int, console: PostDep, session: SessionDep,
               action: Annotated[str, Form()]) -> Response:
    if action not in STATUS_ACTIONS:
        raise HTTPException(422, f"action must be one of {sorted(STATUS_ACTIONS)}")
    project = project_svc.get_project(session, project_id)
    project.status = STATUS_ACTIONS[action]
    session.commit()
    return back(f"/admin/projects/{project_id}")


@router.post("/projects/{project_id}/consolidations")
def run_consolidation(project_id: int, request: Request, background: BackgroundTasks, console: PostDep,
                      session: SessionDep, clock: ClockDep, method: Annotated[str, Form(max_length=50)] = "",
                      params: Annotated[str, Form(max_length=5000)] = "") -> Response:
    project = project_svc.get_project(session, project_id)
    try:
        parsed = json.loads(params) if params.strip() else {}
    except json.JSONDecodeError as exc:
        raise HTTPException(422, f"parameters are not valid JSON: {exc}") from None
    if not isinstance(parsed, dict):
        raise HTTPException(422, "parameters must be a JSON object")
    run = consolidate.start(session, project, method or None, parsed, clock(),
                            job_delay=jobs.start_delay(request.app.state))
    job_id = jobs.job_for(session, consolidate.job_key(run.id)).id
    session.commit()
    background.add_task(jobs.run_here, request.app.state, job_id)
    return back(f"/admin/projects/{project_id}")
