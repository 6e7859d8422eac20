"""Consolidation runs: their rows, their jobs and their lifecycle (pending → running → done or failed).

A run fits its method on a read-only session (`methods.fit_results`) and writes every record and the
workers' skills in one transaction, so a crash leaves no half of them.
"""
from __future__ import annotations

import pickle
import tempfile
from contextlib import contextmanager
from datetime import datetime
from typing import Callable, Iterable, Iterator

from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from annotation_tasks import get_kind
from app.db import read_only_bind
from app.models import Answer, Consolidation, ConsolidationResult, Project, Task, Worker
from app.services import results as results_store
from app.services.consolidate import exclusion
from app.services.consolidate.methods import RangeResults, Results, SpilledResults, compute, fit_results, methods_for
from app.services.errors import NotFound
from app.statuses import RunStatus

SPILL_BATCH = 2_000  # records per pickle when a run's records are made before they are written


@contextmanager
def _made(results: Results | RangeResults | SpilledResults) -> Iterator[Iterable[tuple[int, dict]]]:
    """The `(task_id, record)` of a run to write, once every record can be made without reading the
    database: a run's rows are then inserted in one short write transaction (on SQLite the write
    slot is held from the first insert), not while the ranges of a per-task method are read and
    fitted. Those records are made first into a temporary file, a pickled batch at a time."""
    if not results.reads_database:  # made from the fitted model as they are written
        yield results.items(by_task=True)
        return
    with tempfile.TemporaryFile(prefix="crowdset-results-") as spill:
        batch: list[tuple[int, dict]] = []
        for item in results.items():
            batch.append(item)
            if len(batch) >= SPILL_BATCH:
                pickle.dump(batch, spill, pickle.HIGHEST_PROTOCOL)
                batch = []
        if batch:
            pickle.dump(batch, spill, pickle.HIGHEST_PROTOCOL)
        del batch
        spill.seek(0)

        def read_back() -> Iterator[tuple[int, dict]]:
            while True:
                try:
                    yield from pickle.load(spill)
                except EOFError:
                    return

        yield read_back()




def job_key(consolidation_id: int) -> str:
    return f"consolidate:{consolidation_id}"


def start(session: Session, project: Project, method: str | None, params: dict | None, now: datetime, *,
          job_delay: float = 0.0) -> Consolidation:
    """The run's row and its job (app/jobs), committed together: a run is never left without its job."""
    from app import jobs

    method = method or get_kind(project.kind).default_method
    if method not in methods_for(project.kind):
        compute(session, project, method, params)  # raises the 422 with the choices
    exclusion.check(session, params)
    run = Consolidation(project_id=project.id, method=method, params=dict(params or {}), status=RunStatus.PENDING,
                        worker_skills={}, created_at=now)
    session.add(run)
    session.flush()
    jobs.enqueue(session, "consolidate", job_key(run.id), {"consolidation_id": run.id}, delay=job_delay)
    session.commit()
    return run


def execute(make_session, consolidation_id: int, now: Callable[[], datetime]) -> None:
    """The job's work: compute and store the run's results, idempotently (a run found `done` is left as
    it is, and one an earlier attempt left `running` is computed again). The results, the skills and
    `done` are written in one transaction, so a crash leaves no half of them. Errors are raised: the job
    runner retries or records them (`mark_failed`)."""
    from app.jobs import faults

    with make_session() as session:
        run = session.get(Consolidation, consolidation_id)
        if run is None or run.status in (RunStatus.DONE, RunStatus.FAILED):
            session.commit()
            return
        project = session.get(Project, run.project_id)
        run.status, run.error = RunStatus.RUNNING, None
        session.commit()
        faults.point("consolidate.running")
        # Fitted on a read-only session (on SQLite a deferred transaction: no write lock while it fits);
        # only the writes of the results take the write session.
        with make_session(bind=read_only_bind(session.get_bind())) as reader:
            _, results = fit_results(reader, reader.get(Project, run.project_id), run.method, run.params)
            with _made(results) as items:
                session.execute(delete(ConsolidationResult).where(ConsolidationResult.consolidation_id == run.id))
                results_store.write(session, run.id, items)
            skills = results.skills
            params_with_choice = _with_choice(run.params, results)
            del results, items
            reader.commit()
        faults.point("consolidate.before_commit")
        run.worker_skills = skills
        run.params = params_with_choice
        run.status = RunStatus.DONE
        run.finished_at = now()
        _store_worker_skills(session, project.id, skills)
        session.commit()


def _with_choice(params: dict | None, results: Results | RangeResults | SpilledResults) -> dict:
    """The run's params, with what method auto chose and why under "auto", and the workers the
    exclusion options left out under "excluded" (the export manifest copies the params)."""
    recorded = {k: v for k, v in dict(params or {}).items() if k != exclusion.RECORD}
    if results.chosen:
        recorded["auto"] = results.chosen
    if results.excluded is not None:
        recorded[exclusion.RECORD] = results.excluded
    return recorded


def mark_failed(session: Session, consolidation_id: int, reason: str) -> None:
    """The run's final failure (its job's reason), in the job's transaction; a finished run stays done."""
    run = session.get(Consolidation, consolidation_id)
    if run is not None and run.status != RunStatus.DONE:
        run.status, run.error = RunStatus.FAILED, reason


def mark_retrying(session: Session, consolidation_id: int, reason: str) -> None:
    run = session.get(Consolidation, consolidation_id)
    if run is not None and run.status != RunStatus.DONE:
        run.status, run.error = RunStatus.PENDING, reason


def _store_worker_skills(session: Session, project_id: int, skills: dict) -> None:
    if not skills:
        return
    for worker in session.scalars(select(Worker).join(Answer, Answer.worker_id == Worker.id)
                                  .where(Answer.project_id == project_id).distinct()):
        key = f"{worker.source}:{worker.external_id}"
        if key in skills:
            worker.skill = {**(worker.skill or {}), str(project_id): skills[key]}


def run_now(session: Session, project: Project, method: str | None = None, params: dict | None = None,
            now: datetime | None = None) -> Consolidation:
    """Start and finish a run in this session (builds advance with it)."""
    from app.clock import utcnow

    now = now or utcnow()
    method, results = fit_results(session, project, method, params)
    with _made(results) as items:
        return store_done(session, project.id, method, params, results, items, now)


def store_done(session: Session, project_id: int, method: str, params: dict | None,
               results: Results | RangeResults | SpilledResults, items: Iterable[tuple[int, dict]],
               now: datetime) -> Consolidation:
    """A finished run's row, records and skills, written in the session (fitted before, maybe on another
    session: a build's transition fits on a read-only snapshot and writes here, under the write lock)."""
    run = Consolidation(project_id=project_id, method=method, params=_with_choice(params, results),
                        status=RunStatus.DONE, worker_skills=results.skills, created_at=now, finished_at=now)
    session.add(run)
    session.flush()
    # Inserted a batch at a time, in task-id order (app/services/results.py).
    results_store.write(session, run.id, items)
    _store_worker_skills(session, project_id, run.worker_skills)
    session.flush()
    return run


made = _made  # for callers that fit on one session and write with another (builds.advance)


def get(session: Session, project_id: int, consolidation_id: int) -> Consolidation:
    run = session.get(Consolidation, consolidation_id)
    if run is None or run.project_id != project_id:
        raise NotFound(f"consolidation {consolidation_id} not found in project {project_id}")
    return run


def latest(session: Session, project_id: int) -> Consolidation | None:
    return session.scalars(select(Consolidation).where(Consolidation.project_id == project_id,
                                                       Consolidation.status == RunStatus.DONE)
                           .order_by(Consolidation.id.desc()).limit(1)).first()


def current(session: Session, project_id: int) -> Consolidation | None:
    """The latest finished run, if no answer came in since it started: an export made right after the
    last answer (whose stage job consolidates a moment later) must not silently use the votes before it."""
    run = latest(session, project_id)
    if run is None:
        return None
    newer = session.scalar(select(Answer.id).where(Answer.project_id == project_id,
                                                   Answer.submitted_at >= run.created_at).limit(1))
    return None if newer is not None else run


def task_payloads(session: Session, project_id: int) -> dict[int, Task]:
    return {t.id: t for t in session.scalars(select(Task).where(Task.project_id == project_id))}
