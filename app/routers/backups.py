"""Admin routes for backups as jobs: request one, follow it, download it (checked: 410 once it is gone)."""
from __future__ import annotations

from datetime import datetime
from typing import Any

from fastapi import APIRouter, BackgroundTasks, Request
from fastapi.responses import FileResponse
from pydantic import BaseModel
from sqlalchemy import select
from sqlalchemy.orm import Session

from app import backup, jobs
from app.deps import AdminDep, ClockDep, ReadSessionDep, SessionDep
from app.models import Backup, Job

router = APIRouter(prefix="/api/v1", tags=["admin: backups"])


class BackupOut(BaseModel):
    id: int
    status: str
    error: str | None = None
    job_id: int | None = None
    manifest: dict[str, Any]
    created_at: datetime
    finished_at: datetime | None = None
    file_url: str


def backup_out(session: Session, row: Backup) -> BackupOut:
    job_id = session.scalar(select(Job.id).where(Job.dedup_key == backup.job_key(row.id)))
    return BackupOut(id=row.id, status=row.status, error=row.error, job_id=job_id, manifest=row.manifest,
                     created_at=row.created_at, finished_at=row.finished_at, file_url=f"/api/v1/backups/{row.id}/file")


@router.post("/backups", status_code=201, response_model=BackupOut)
def create_backup(request: Request, background: BackgroundTasks, session: SessionDep, clock: ClockDep,
                  _: AdminDep) -> BackupOut:
    """A backup of the whole database, written by a job into `backups_root`; follow it here or at its job."""
    row = backup.request_backup(session, clock(), job_delay=jobs.start_delay(request.app.state))
    out = backup_out(session, row)
    session.commit()
    background.add_task(jobs.run_here, request.app.state, out.job_id)
    return out


@router.get("/backups", response_model=list[BackupOut])
def list_backups(session: ReadSessionDep, _: AdminDep) -> list[BackupOut]:
    return [backup_out(session, row) for row in session.scalars(select(Backup).order_by(Backup.id.desc()).limit(100))]


@router.get("/backups/{backup_id}", response_model=BackupOut)
def get_backup(backup_id: int, session: ReadSessionDep, _: AdminDep) -> BackupOut:
    return backup_out(session, backup.get_backup(session, backup_id))


@router.get("/backups/{backup_id}/file", response_class=FileResponse,
            responses={409: {"description": "not written yet"}, 410: {"description": "the file is gone or changed"}})
def backup_file(backup_id: int, session: ReadSessionDep, _: AdminDep) -> FileResponse:
    row = backup.get_backup(session, backup_id)
    path = backup.checked_file(row)
    return FileResponse(path, media_type="application/octet-stream", filename=path.name)
