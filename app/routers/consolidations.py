"""Admin routes for consolidation runs and exports."""
from __future__ import annotations

from typing import Any

from fastapi import APIRouter, BackgroundTasks, Request
from fastapi.responses import FileResponse
from pydantic import BaseModel, Field
from sqlalchemy import select
from sqlalchemy.orm import Session

from app import jobs
from app.deps import AdminDep, ClockDep, ReadSessionDep, SessionDep
from app.models import Consolidation, Export
from app.schemas import Body
from app.services import consolidate, exporting
from app.services import projects as project_svc
from app.services import results as results_store
from app.services.errors import NotFound

router = APIRouter(prefix="/api/v1", tags=["admin: results"])


class ConsolidationIn(Body):
    method: str | None = Field(None, max_length=50, description="default: the kind's own merge")
    params: dict[str, Any] = Field(default_factory=dict)


class ConsolidationOut(BaseModel):
    id: int
    project_id: int
    method: str
    params: dict[str, Any]
    status: str
    error: str | None = None
    job_id: int | None = None
    results: dict[str, Any] | None = None
    worker_skills: dict[str, Any] | None = None
    excluded_workers: int | None = Field(None, description="workers whose votes the run left out "
                                         "(params.exclude_suspicious / exclude_workers; who and why: params.excluded)")


def consolidation_out(session: Session, run: Consolidation, full: bool) -> ConsolidationOut:
    """The run; in `full` with its per-task results (`{"<task_id>": record}`, in task-id order)."""
    return ConsolidationOut(id=run.id, project_id=run.project_id, method=run.method, params=run.params,
                            status=run.status, error=run.error, job_id=_job_id(session, consolidate.job_key(run.id)),
                            results=results_store.as_dict(session, run.id) if full else None,
                            worker_skills=run.worker_skills if full else None,
                            excluded_workers=(run.params.get("excluded") or {}).get("count"))


@router.post("/projects/{project_id}/consolidations", status_code=201, response_model=ConsolidationOut,
             response_model_exclude_none=True)
def create_consolidation(project_id: int, body: ConsolidationIn, request: Request, background: BackgroundTasks,
                         session: SessionDep, clock: ClockDep, _: AdminDep) -> ConsolidationOut:
    project = project_svc.get_project(session, project_id)
    run = consolidate.start(session, project, body.method, body.params, clock(),
                            job_delay=jobs.start_delay(request.app.state))
    out = consolidation_out(session, run, full=False)
    session.commit()
    background.add_task(jobs.run_here, request.app.state, out.job_id)
    return out


@router.get("/projects/{project_id}/consolidations/{consolidation_id}", response_model=ConsolidationOut,
            response_model_exclude_none=True)
def get_consolidation(project_id: int, consolidation_id: int, session: ReadSessionDep,
                      _: AdminDep) -> ConsolidationOut:
    return consolidation_out(session, consolidate.get(session, project_id, consolidation_id), full=True)


class OverrideIn(Body):
    result: dict[str, Any]
    note: str | None = Field(None, max_length=2000)


@router.put("/projects/{project_id}/consolidations/{consolidation_id}/tasks/{task_id}/override",
            response_model=ConsolidationOut, response_model_exclude_none=True)
def override_result(project_id: int, consolidation_id: int, task_id: int, body: OverrideIn, session: SessionDep,
                    _: AdminDep) -> ConsolidationOut:
    """An author correction of one consolidated result; exports apply it and list it in the manifest."""
    run = consolidate.get(session, project_id, consolidation_id)
    if results_store.set_override(session, run.id, task_id, body.result, note=body.note) is None:
        raise NotFound(f"task {task_id} has no result in consolidation {consolidation_id}")
    out = consolidation_out(session, run, full=True)  # read in this transaction: none stays open after
    session.commit()
    return out


class ExportIn(Body):
    format: str | None = Field(None, max_length=50, description="default: the kind's release format")
    consolidation_id: int | None = None
    raw_worker_ids: bool = Field(False, description=(
        "Name workers by their platform ids (Prolific PIDs, MTurk WorkerIds) instead of the deployment's "
        "pseudonyms; the manifest records it."))


class ExportOut(BaseModel):
    id: int
    project_id: int | None
    build_id: int | None
    format: str
    version: int
    status: str
    progress: float
    error: str | None = None
    manifest: dict[str, Any]
    file_url: str
    job_id: int | None = None
    raw_worker_ids: bool = False


def _job_id(session: Session, key: str) -> int | None:
    job = jobs.job_for(session, key)
    return job.id if job is not None else None


def export_out(session: Session, export: Export) -> ExportOut:
    return ExportOut(id=export.id, project_id=export.project_id, build_id=export.build_id, format=export.format,
                     version=export.version, status=export.status, progress=export.progress, error=export.error,
                     manifest=export.manifest, file_url=f"/api/v1/exports/{export.id}/file",
                     job_id=_job_id(session, exporting.job_key(export.id)), raw_worker_ids=export.raw_worker_ids)


@router.post("/projects/{project_id}/exports", status_code=201, response_model=ExportOut)
def create_export(project_id: int, body: ExportIn, request: Request, background: BackgroundTasks,
                  session: SessionDep, clock: ClockDep, _: AdminDep) -> ExportOut:
    project = project_svc.get_project(session, project_id)
    export = exporting.start(session, project, body.format, body.consolidation_id, clock(),
                             job_delay=jobs.start_delay(request.app.state), raw_worker_ids=body.raw_worker_ids)
    out = export_out(session, export)
    session.commit()
    background.add_task(jobs.run_here, request.app.state, out.job_id)
    return out


@router.get("/projects/{project_id}/exports", response_model=list[ExportOut])
def list_exports(project_id: int, session: ReadSessionDep, _: AdminDep) -> list[ExportOut]:
    project_svc.get_project(session, project_id)
    return [export_out(session, e) for e in session.scalars(select(Export).where(Export.project_id == project_id)
                                                   .order_by(Export.id))]


@router.get("/exports/{export_id}", response_model=ExportOut)
def get_export(export_id: int, session: ReadSessionDep, _: AdminDep) -> ExportOut:
    return export_out(session, exporting.get(session, export_id))


@router.get("/exports/{export_id}/file", response_class=FileResponse)
def export_file(export_id: int, session: ReadSessionDep, _: AdminDep) -> FileResponse:
    export = exporting.get(session, export_id)
    path = exporting.zip_file(export)
    return FileResponse(path, media_type="application/zip", filename=f"{export.format}-v{export.version}.zip")
