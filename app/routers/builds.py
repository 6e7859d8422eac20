"""Admin routes for dataset builds (recipes that chain stage projects)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import APIRouter, Request
from pydantic import Field
from sqlalchemy import select

from app import jobs
from app.deps import AdminDep, ClockDep, SessionDep, SettingsDep
from app.models import Build
from app.paths import resolve_under
from app.schemas import Body
from app.services import builds
from app.services.errors import Invalid

router = APIRouter(prefix="/api/v1", tags=["admin: builds"])


class BuildIn(Body):
    recipe: str = Field(max_length=50, description=", ".join(sorted(builds.RECIPES)))
    source: str = Field(min_length=1, max_length=1000, description="path under the server's sources root")
    images: str | None = Field(None, max_length=1000, description="image folder under the sources root")
    params: dict[str, Any] = Field(default_factory=dict)


def _under_sources(root: Path, relative: str, field: str) -> Path:
    path = resolve_under(root, relative, directories=True)
    if path is None:
        raise Invalid([{"loc": ["body", field], "msg": f"{relative!r} is not a file or folder under the sources root",
                        "type": "value_error"}])
    return path


@router.post("/builds", status_code=201)
def create_build(body: BuildIn, session: SessionDep, settings: SettingsDep, clock: ClockDep, _: AdminDep) -> dict:
    root = Path(settings.sources_root)
    source = _under_sources(root, body.source, "source")
    images = _under_sources(root, body.images, "images") if body.images else None
    build = builds.create_build(session, recipe_name=body.recipe, source=source, images=images, params=body.params,
                                media_root=Path(settings.media_root), now=clock())
    return builds.describe(session, build, clock())


@router.get("/builds/{build_id}")
def get_build(build_id: int, request: Request, session: SessionDep, clock: ClockDep, _: AdminDep) -> dict:
    """The build; a stage found complete queues its transition (a job), run here when this process
    runs jobs, so the reply shows the next stage."""
    build = builds.get_build(session, build_id)
    job_id = builds.request_advance(session, build, jobs.start_delay(request.app.state))
    if job_id is not None:
        jobs.run_here(request.app.state, job_id)
        if getattr(request.app.state, "job_runner", None) is not None:  # its own thread may hold it
            jobs.wait_while_running(request.app.state.sessionmaker, job_id)
        build = builds.get_build(session, build_id)
        session.refresh(build)
    return builds.describe(session, build, clock())


@router.get("/builds")
def list_builds(session: SessionDep, clock: ClockDep, _: AdminDep) -> list[dict]:
    return [builds.describe(session, b, clock()) for b in session.scalars(select(Build).order_by(Build.id))]


@router.get("/recipes")
def list_recipes(_: AdminDep) -> list[dict]:
    return [{"name": r.name, "description": r.description, "export_format": r.export_format,
             "stages": [{"name": s.name, "kind": s.kind, "redundancy": s.redundancy, "method": s.method,
                         "adaptive": s.adaptive} for s in r.stages],
             "params": [{"name": p.name, "default": p.default, "help": p.help} for p in r.all_params]}
            for r in builds.RECIPES.values()]
