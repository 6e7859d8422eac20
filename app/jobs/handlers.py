"""The kinds of job: what each runs, and what a final failure or a retry writes on its domain row."""
from __future__ import annotations

from pathlib import Path

from sqlalchemy.orm import Session

from app.jobs import faults, handler


def _consolidation_failed(session: Session, payload: dict, reason: str) -> None:
    from app.services import consolidate

    consolidate.mark_failed(session, payload["consolidation_id"], reason)


def _consolidation_retrying(session: Session, payload: dict, reason: str) -> None:
    from app.services import consolidate

    consolidate.mark_retrying(session, payload["consolidation_id"], reason)


@handler("consolidate", failed=_consolidation_failed, retrying=_consolidation_retrying)
def consolidate_job(ctx, payload: dict) -> None:
    from app.services import consolidate

    consolidate.execute(ctx.session, payload["consolidation_id"], ctx.now)


def _export_failed(session: Session, payload: dict, reason: str) -> None:
    from app.services import exporting

    exporting.mark_failed(session, payload["export_id"], reason)


def _export_retrying(session: Session, payload: dict, reason: str) -> None:
    from app.services import exporting

    exporting.mark_retrying(session, payload["export_id"], reason)


@handler("export", failed=_export_failed, retrying=_export_retrying)
def export_job(ctx, payload: dict) -> None:
    from app.services import exporting

    exporting.execute(ctx.session, payload["export_id"], Path(ctx.settings.exports_root))


def _advance_failed(session: Session, payload: dict, reason: str) -> None:
    from app.services import builds

    builds.record_advance_failure(session, payload["project_id"], reason)


@handler("advance", failed=_advance_failed)
def advance_job(ctx, payload: dict) -> None:
    """A build's stage transition: consolidate the finished stage on a read-only snapshot, then store it and
    create the next one in one short transaction (`builds.advance`), so that a crash leaves the build as it
    was, to be advanced again."""
    from app.models import Project
    from app.services import builds

    with ctx.session() as session:
        project = session.get(Project, payload["project_id"])
        build_id = project.build_id if project is not None else None
        session.commit()  # no transaction left open while `advance` fits (on SQLite: the write lock)
        if build_id is None:
            return
        builds.advance(session, build_id, ctx.now())
    faults.point("advance.committed")


@handler("refit")
def refit_job(ctx, payload: dict) -> None:
    """An adaptive project's refit: decide the tasks that reached their required answers
    (app/services/refits.py; idempotent, coalesced: one pending a project)."""
    from app.services import refits

    refits.decide_pending(ctx.session, payload["project_id"])
    faults.point("refit.committed")


@handler("gold")
def gold_job(ctx, payload: dict) -> None:
    """A worker's gold check after a gold answer: block them if their gold accuracy fell below the
    project's threshold (idempotent: run again, it reads the same answers)."""
    from app.services import gold

    with ctx.session() as session:
        gold.check_worker(session, payload["project_id"], payload["worker_id"])
        faults.point("gold.before_commit")
        session.commit()


def _backup_failed(session: Session, payload: dict, reason: str) -> None:
    from app import backup

    backup.mark_failed(session, payload["backup_id"], reason)


def _backup_retrying(session: Session, payload: dict, reason: str) -> None:
    from app import backup

    backup.mark_retrying(session, payload["backup_id"], reason)


@handler("backup", failed=_backup_failed, retrying=_backup_retrying)
def backup_job(ctx, payload: dict) -> None:
    """A backup of the whole database into `backups_root` (app/backup.py: file, then manifest, then `done`)."""
    from app import backup

    backup.execute(ctx.session, payload["backup_id"], Path(ctx.settings.backups_root), ctx.now)
