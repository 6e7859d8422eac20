"""Liveness and readiness probes for load balancers and orchestrators (`/healthz/live`, `/healthz/ready`)."""
from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import PlainTextResponse
from prometheus_client import CONTENT_TYPE_LATEST
from sqlalchemy import text

from app.deps import AdminDep, ReadSessionDep
from app.migrate import current_revision, head_revision
from app.observability import metrics_text
from app.services.provenance import crowdset_version

router = APIRouter(tags=["health"])


@router.get("/healthz/live", summary="The process answers (no database round trip)")
def live() -> dict[str, str]:
    return {"status": "ok", "version": crowdset_version()}


@router.get("/healthz/ready", summary="The database answers and its schema is the one this version needs",
            responses={503: {"description": "database unreachable, or its schema not at head"}})
def ready(session: ReadSessionDep) -> dict[str, str]:
    try:
        session.execute(text("SELECT 1"))
        current = current_revision(session.connection())
    except Exception as exc:  # the one place where any database failure means "not ready"
        raise HTTPException(503, f"database unavailable: {type(exc).__name__}") from None
    head = head_revision()
    if current != head:
        raise HTTPException(503, f"database schema at {current or 'none'}, this version needs {head}: "
                                 "run `crowdset migrate`")
    return {"status": "ok", "version": crowdset_version(), "schema": current}


@router.get("/healthz", summary="Same as /healthz/ready (kept for existing probes)",
            responses={503: {"description": "database unreachable, or its schema not at head"}})
def healthz(session: ReadSessionDep) -> dict[str, str]:
    return ready(session)


@router.get("/metrics", summary="Prometheus metrics of this process and its database (admin token)",
            response_class=PlainTextResponse,
            responses={401: {"description": "no admin token"}, 200: {"content": {"text/plain": {}}}})
def metrics(request: Request, _: AdminDep) -> PlainTextResponse:
    return PlainTextResponse(metrics_text(request.app.state), media_type=CONTENT_TYPE_LATEST)
