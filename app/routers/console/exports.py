"""The exports tab: every export, starting one, its page and its download."""
from __future__ import annotations

from pathlib import Path
from typing import Annotated

from fastapi import BackgroundTasks, Form, Request
from fastapi.responses import FileResponse, HTMLResponse, Response

from app import jobs
from app.deps import ClockDep, SessionDep
from app.models import Project
from app.routers.console.common import ConsoleDep, PostDep, back, page, router, to_json
from app.services import console_views as views
from app.services import exporting
from app.services import projects as project_svc


@router.get("/exports", response_class=HTMLResponse)
def exports_page(request: Request, console: ConsoleDep, session: SessionDep) -> HTMLResponse:
    return page(request, console, "exports.html", **views.exports_list(session))


@router.post("/projects/{project_id}/exports")
def create_export(project_id: int, request: Request, background: BackgroundTasks, console: PostDep,
                  session: SessionDep, clock: ClockDep, format: Annotated[str, Form(max_length=50)] = "",
                  consolidation_id: Annotated[str, Form(max_length=20)] = "") -> Response:
    project = project_svc.get_project(session, project_id)
    run_id = int(consolidation_id) if consolidation_id.strip().isdigit() else None
    export = exporting.start(session, project, format or None, run_id, clock(),
                             job_delay=jobs.start_delay(request.app.state))
    job_id = jobs.job_for(session, exporting.job_key(export.id)).id
    session.commit()
    background.add_task(jobs.run_here, request.app.state, job_id)
    return back(f"/admin/exports/{export.id}")


@router.get("/exports/{export_id}", response_class=HTMLResponse)
def export_page(export_id: int, request: Request, console: ConsoleDep, session: SessionDep) -> HTMLResponse:
    export = exporting.get(session, export_id)
    project = session.get(Project, export.project_id) if export.project_id else None
    return page(request, console, "export.html", export=export, project=project,
                job=jobs.job_for(session, exporting.job_key(export.id)),
                manifest_json=to_json(export.manifest) if export.manifest else None)


@router.get("/exports/{export_id}/download")
def download_export(export_id: int, console: ConsoleDep, session: SessionDep) -> FileResponse:
    export = exporting.get(session, export_id)
    path = Path(exporting.zip_file(export))
    return FileResponse(path, media_type="application/zip", filename=f"{export.format}-v{export.version}.zip")
