"""Admin routes for a project's machine votes: upload a predictor's answers, list them (docs/machine-worker.md)."""
from __future__ import annotations

from typing import Any, Iterator, Literal

from fastapi import APIRouter, Request
from fastapi.responses import StreamingResponse
from pydantic import Field

from app.db import read_only_bind
from app.deps import AdminDep, ClockDep, ReadSessionDep, SessionDep
from app.schemas import Body
from app.services import predictions as svc
from app.services.projects import get_project

router = APIRouter(prefix="/api/v1", tags=["admin: machine votes"])


class PredictionsIn(Body):
    predictor: str = Field(min_length=1, max_length=100, description=(
        "the predictor's name: its votes are a worker of source `machine` with this external id"))
    format: Literal["jsonl", "csv"] = "jsonl"
    data: str = Field(max_length=50_000_000, description=(
        "JSONL: one {\"task\": external id (or \"task_id\"), \"answer\": {...}, \"score\": 0..1} a line; CSV: "
        "columns task, answer (JSON), score"))


@router.post("/projects/{project_id}/predictions", status_code=201)
def upload_predictions(project_id: int, body: PredictionsIn, session: SessionDep, clock: ClockDep,
                       _: AdminDep) -> dict[str, Any]:
    project = get_project(session, project_id)
    return svc.import_predictions(session, project, body.predictor, body.data, body.format, clock())


@router.get("/projects/{project_id}/predictions", response_class=StreamingResponse,
            responses={200: {"content": {"application/x-ndjson": {}}}})
def list_predictions(project_id: int, request: Request, session: ReadSessionDep, _: AdminDep) -> StreamingResponse:
    get_project(session, project_id)
    make_session = request.app.state.sessionmaker
    bind = read_only_bind(request.app.state.engine)

    def chunks() -> Iterator[str]:
        with make_session(bind=bind) as stream_session:
            yield from svc.machine_votes_jsonl(stream_session, project_id)

    return StreamingResponse(chunks(), media_type="application/x-ndjson")
