"""Admin routes for projects, tasks, progress, answers and workers."""
from __future__ import annotations

import math
from typing import Iterator, Literal

from fastapi import APIRouter, Query, Request
from fastapi.responses import StreamingResponse
from sqlalchemy import select

from app.db import read_only_bind
from app.deps import AdminDep, ClockDep, ReadSessionDep, SessionDep
from app.models import Project
from app.schemas import (
    AdaptivePolicy,
    GoldIn,
    Progress,
    ProjectCreate,
    ProjectOut,
    ProjectUpdate,
    TaskOut,
    TaskPage,
    TasksCreate,
    TasksCreated,
)
from app.services import answer_rows
from app.services import projects as svc
from app.services.errors import Invalid
from app.services.gold import kofn_against_gold
from app.services.predictions import machine_votes_jsonl
from app.statuses import TaskStatus
from app.worker_core.lease_order import check_config

router = APIRouter(prefix="/api/v1", tags=["admin: projects"])


def project_out(project: Project) -> ProjectOut:
    return ProjectOut(
        id=project.id, name=project.name, kind=project.kind, redundancy=project.redundancy,
        lease_seconds=project.lease_seconds, adaptive=project.adaptive, instructions=project.instructions,
        config=project.config, status=project.status, build_id=project.build_id, stage=project.stage,
        created_at=project.created_at, annotate_url=f"/annotate/{project.id}", identity=project.identity,
    )


@router.post("/projects", status_code=201, response_model=ProjectOut)
def create_project(body: ProjectCreate, session: SessionDep, clock: ClockDep, _: AdminDep) -> ProjectOut:
    adaptive = body.adaptive
    if adaptive is True:
        adaptive = AdaptivePolicy()
    adaptive_dict = adaptive.model_dump() if adaptive else None
    if adaptive_dict and adaptive_dict["min_votes"] > adaptive_dict["max_votes"]:
        raise Invalid([{"loc": ["body", "adaptive", "min_votes"], "msg": "min_votes must not exceed max_votes",
                        "type": "value_error"}])
    if check_config(body.config):
        raise Invalid(check_config(body.config))
    project = svc.create_project(
        session, name=body.name, kind=body.kind, redundancy=body.redundancy, lease_seconds=body.lease_seconds,
        adaptive=adaptive_dict, instructions=body.instructions, config=body.config, now=clock(),
        identity=body.identity,
    )
    return project_out(project)


@router.get("/projects", response_model=list[ProjectOut])
def list_projects(session: ReadSessionDep, _: AdminDep) -> list[ProjectOut]:
    return [project_out(p) for p in session.scalars(select(Project).order_by(Project.id))]


@router.get("/projects/{project_id}", response_model=ProjectOut)
def get_project(project_id: int, session: ReadSessionDep, _: AdminDep) -> ProjectOut:
    return project_out(svc.get_project(session, project_id))


@router.patch("/projects/{project_id}", response_model=ProjectOut)
def update_project(project_id: int, body: ProjectUpdate, session: SessionDep, _: AdminDep) -> ProjectOut:
    project = svc.get_project(session, project_id)
    if body.config is not None and check_config(body.config):
        raise Invalid(check_config(body.config))
    for field, value in body.model_dump(exclude_none=True).items():
        setattr(project, field, value)
    session.commit()
    return project_out(project)


@router.post("/projects/{project_id}/tasks", status_code=201, response_model=TasksCreated)
def create_tasks(project_id: int, body: TasksCreate, request: Request, session: SessionDep, clock: ClockDep,
                 _: AdminDep) -> TasksCreated:
    limit = request.app.state.settings.max_tasks_per_request
    if len(body.tasks) > limit:
        raise Invalid([{"loc": ["body", "tasks"], "msg": f"at most {limit} tasks per request", "type": "too_long"}])
    project = svc.get_project(session, project_id)
    ids = svc.add_tasks(session, project, [t.model_dump() for t in body.tasks], clock())
    return TasksCreated(created=len(ids), task_ids=ids)


@router.get("/projects/{project_id}/tasks", response_model=TaskPage)
def list_tasks(project_id: int, session: ReadSessionDep, _: AdminDep,
               status: TaskStatus | None = None,
               limit: int = Query(100, ge=1, le=1000), cursor: int | None = Query(None, ge=0)) -> TaskPage:
    project = svc.get_project(session, project_id)
    tasks, next_cursor = svc.list_tasks(session, project, status, limit, cursor)
    return TaskPage(tasks=[TaskOut(id=t.id, external_id=t.external_id, status=t.status, payload=t.payload,
                                   required_answers=t.required_answers, answers_count=t.answers_count,
                                   is_gold=t.is_gold) for t in tasks], next_cursor=next_cursor)


@router.put("/projects/{project_id}/tasks/{task_id}/gold")
def set_gold(project_id: int, task_id: int, body: GoldIn, session: SessionDep, clock: ClockDep,
             _: AdminDep) -> dict:
    project = svc.get_project(session, project_id)
    return {"task_id": task_id, "gold": svc.set_gold(session, project, task_id, body.answer, clock())}


@router.delete("/projects/{project_id}/tasks/{task_id}/gold")
def remove_gold(project_id: int, task_id: int, session: SessionDep, _: AdminDep) -> dict:
    """The task is no longer gold: its gold answer is deleted (its workers' answers stay)."""
    project = svc.get_project(session, project_id)
    return {"task_id": task_id, "was_gold": svc.remove_gold(session, project, task_id)}


@router.get("/projects/{project_id}/progress", response_model=Progress)
def get_progress(project_id: int, session: ReadSessionDep, clock: ClockDep, _: AdminDep) -> Progress:
    return Progress(**svc.progress(session, svc.get_project(session, project_id), clock()))


@router.get("/projects/{project_id}/answers", response_class=StreamingResponse,
            responses={200: {"content": {"application/x-ndjson": {}, "text/csv": {}}}})
def get_answers(project_id: int, request: Request, session: ReadSessionDep, _: AdminDep,
                format: Literal["jsonl", "csv"] = "jsonl",
                include_machine: bool = Query(False, description=(
                    "also the machine votes (JSONL only), each marked `\"machine\": true`"))) -> StreamingResponse:
    svc.get_project(session, project_id)
    if include_machine and format == "csv":
        raise Invalid([{"loc": ["query", "include_machine"], "type": "value_error",
                        "msg": "machine votes are listed in the JSONL answers only (format=jsonl)"}])
    make_session = request.app.state.sessionmaker
    bind = read_only_bind(request.app.state.engine)
    encode = answer_rows.answers_csv if format == "csv" else answer_rows.answers_jsonl

    def chunks() -> Iterator[str]:
        # Its own session: the response streams after the request's dependencies have closed.
        with make_session(bind=bind) as stream_session:
            yield from encode(stream_session, project_id)
            if include_machine:
                yield from machine_votes_jsonl(stream_session, project_id)

    if format == "csv":
        return StreamingResponse(chunks(), media_type="text/csv",
                                 headers={"Content-Disposition":
                                          f'attachment; filename="project-{project_id}-answers.csv"'})
    return StreamingResponse(chunks(), media_type="application/x-ndjson")


@router.get("/projects/{project_id}/workers")
def project_workers(project_id: int, session: ReadSessionDep, _: AdminDep) -> list[dict]:
    return svc.worker_stats(session, svc.get_project(session, project_id))


@router.get("/projects/{project_id}/quality/kofn")
def kofn_quality(project_id: int, session: ReadSessionDep, _: AdminDep) -> list[dict]:
    """Precision and recall of each k-of-n rule against the gold tasks (NaN precision: nothing kept)."""
    rows = kofn_against_gold(session, svc.get_project(session, project_id))
    return [{k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()} for row in rows]
