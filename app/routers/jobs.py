"""Admin routes for background jobs: their state, attempts, progress and why one failed."""
from __future__ import annotations

from datetime import datetime
from typing import Any

from fastapi import APIRouter, Query
from pydantic import BaseModel
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.deps import AdminDep, ReadSessionDep
from app.models import Export, Job
from app.services.errors import NotFound
from app.statuses import JobStatus

router = APIRouter(prefix="/api/v1", tags=["admin: jobs"])


class JobOut(BaseModel):
    id: int
    kind: str
    status: str
    payload: dict[str, Any]
    attempts: int
    max_attempts: int
    progress: float
    error: str | None = None
    lease_owner: str | None = None
    lease_expires_at: datetime | None = None
    run_after: datetime
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None


def job_out(session: Session, job: Job) -> JobOut:
    progress = job.progress
    if job.kind == "export" and job.status != JobStatus.DONE:  # the export row carries the writer's progress
        export = session.get(Export, job.payload.get("export_id"))
        progress = export.progress if export is not None else progress
    return JobOut(id=job.id, kind=job.kind, status=job.status, payload=job.payload, attempts=job.attempts,
                  max_attempts=job.max_attempts, progress=progress, error=job.error, lease_owner=job.lease_owner,
                  lease_expires_at=job.lease_expires_at, run_after=job.run_after, created_at=job.created_at,
                  started_at=job.started_at, finished_at=job.finished_at)


@router.get("/jobs/{job_id}", response_model=JobOut)
def get_job(job_id: int, session: ReadSessionDep, _: AdminDep) -> JobOut:
    job = session.get(Job, job_id)
    if job is None:
        raise NotFound(f"job {job_id} not found")
    return job_out(session, job)


@router.get("/jobs", response_model=list[JobOut])
def list_jobs(session: ReadSessionDep, _: AdminDep, status: str | None = Query(None, max_length=20),
              kind: str | None = Query(None, max_length=50),
              limit: int = Query(100, ge=1, le=1000)) -> list[JobOut]:
    stmt = select(Job)
    if status:
        stmt = stmt.where(Job.status == status)
    if kind:
        stmt = stmt.where(Job.kind == kind)
    return [job_out(session, j) for j in session.scalars(stmt.order_by(Job.id.desc()).limit(limit))]
